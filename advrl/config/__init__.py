"""advrl.config"""


def dotted_leaves(d: dict, prefix: str = "") -> dict:
    """{dotted key: leaf value} of the nested dict `d` (a config as plain containers), each key
    under `prefix` when one is given: ``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        out.update(dotted_leaves(v, key) if isinstance(v, dict) else {key: v})
    return out
