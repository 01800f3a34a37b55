"""A small pure-python look inside a PDF: its page count and decoded content streams."""
import re
import zlib

_STREAM = re.compile(rb"\bobj\s*<<(.*?)>>\s*stream\r?\n", re.S)


def streams(pdf: bytes) -> list[tuple[bytes, bytes]]:
    """(dictionary, decoded data) of every stream (FlateDecode inflated, ASCII85 first if used)."""
    import base64

    out = []
    for m in _STREAM.finditer(pdf):
        d = m.group(1)
        data = pdf[m.end():pdf.find(b"endstream", m.end())].strip()
        if b"ASCII85Decode" in d:
            data = data[2:] if data.startswith(b"<~") else data
            data = base64.a85decode(data[:-2] if data.endswith(b"~>") else data)
        if b"FlateDecode" in d:
            data = zlib.decompress(data)
        out.append((d, data))
    return out


def page_count(pdf: bytes) -> int:
    return len(re.findall(rb"/Type\s*/Page[^s]", pdf))


def content_streams(pdf: bytes) -> list[bytes]:
    """Decoded streams that are page content (drawing operators), not images or fonts."""
    return [data for d, data in streams(pdf)
            if b"/Subtype" not in d and (b" Tf" in data or b" re" in data or b" Do" in data)]
