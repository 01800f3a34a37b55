"""Reports rendered from stored run records only."""
