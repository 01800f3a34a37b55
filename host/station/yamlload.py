"""Strict YAML loading for station config files: duplicate keys are errors (PyYAML silently keeps
the last one), and every mapping remembers the line of each key so validation errors can name it."""
from __future__ import annotations

import yaml

from host.errors import ConfigError


class _Lines(dict):
    """A dict that also carries ``__lines__``: key -> 1-based line number in the source file."""

    __slots__ = ("lines",)


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate mapping keys and records key lines."""

    source_path = "<yaml>"

    def construct_mapping(self, node, deep=False):
        if not isinstance(node, yaml.MappingNode):
            return super().construct_mapping(node, deep=deep)
        self.flatten_mapping(node)
        out = _Lines()
        out.lines = {}
        for key_node, value_node in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                hash(key)
            except TypeError:
                raise ConfigError("mapping key is not hashable", path=self.source_path,
                                  line=key_node.start_mark.line + 1, value=key) from None
            if key in out:
                raise ConfigError(
                    f"duplicate key {key!r} (first defined on line {out.lines[key]})",
                    path=self.source_path, line=key_node.start_mark.line + 1, field=str(key))
            out[key] = self.construct_object(value_node, deep=deep)
            out.lines[key] = key_node.start_mark.line + 1
        return out


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
                              _StrictLoader.construct_mapping)


def _check_duplicates(node, path: str, trail: str = "") -> None:
    """Walk the composed node tree: a key given twice in one mapping is an error naming its full
    key path (the constructor below would only know the key)."""
    if isinstance(node, yaml.MappingNode):
        seen: dict = {}
        for key_node, value_node in node.value:
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else None
            where = f"{trail}.{key}" if trail else str(key)
            if key is not None and key in seen:
                raise ConfigError(f"duplicate key {key!r} (first defined on line {seen[key]})",
                                  path=path, line=key_node.start_mark.line + 1, field=where)
            if key is not None:
                seen[key] = key_node.start_mark.line + 1
            _check_duplicates(value_node, path, where)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _check_duplicates(item, path, f"{trail}[{i}]")


def load_yaml(text: str, path: str = "<yaml>"):
    """Parse YAML text strictly. Raises ConfigError naming the file and line on any problem."""
    loader_cls = type("_Loader", (_StrictLoader,), {"source_path": str(path)})
    try:
        _check_duplicates(yaml.compose(text, Loader=yaml.SafeLoader), str(path))
    except yaml.YAMLError:
        pass  # reported with its line by the full load below
    loader = loader_cls(text)
    try:
        return loader.get_single_data()
    except ConfigError:
        raise
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"not valid YAML: {problem}", path=str(path), line=line) from exc
    finally:
        loader.dispose()


def line_of(data, key_path: tuple) -> int | None:
    """The source line of ``key_path`` (tuple of keys/indexes) in data from :func:`load_yaml`."""
    node, line = data, None
    for key in key_path:
        if isinstance(node, _Lines) and key in node:
            line = node.lines.get(key, line)
            node = node[key]
        elif isinstance(node, list) and isinstance(key, int) and 0 <= key < len(node):
            node = node[key]
        else:
            break
    return line


def plain(data):
    """Deep-convert loader dicts to plain dicts (for snapshots and hashing)."""
    if isinstance(data, dict):
        return {k: plain(v) for k, v in data.items()}
    if isinstance(data, list):
        return [plain(v) for v in data]
    return data
