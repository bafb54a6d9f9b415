"""``NAME=VALUE`` command-line overrides of a frozen parameter dataclass (``--mujoco``, ``--xpbd-param``).

Each value is converted to the type of the field's default; tuple fields take comma-separated
floats. The result is a dict for ``dataclasses.replace``.
"""

from __future__ import annotations

from dataclasses import fields


def field_overrides(defaults, items: list[str]) -> dict:
    """``items`` (``NAME=VALUE`` strings) as overrides of the dataclass instance ``defaults``;
    ValueError names an unknown field and lists the known ones."""
    names = [f.name for f in fields(defaults)]
    overrides = {}
    for item in items:
        name, _, value = item.partition("=")
        if name not in names:
            raise ValueError(f"{item!r}: {name!r} is not a {type(defaults).__name__} field ({', '.join(names)})")
        default = getattr(defaults, name)
        overrides[name] = tuple(float(v) for v in value.split(",")) if isinstance(default, tuple) else type(default)(value)
    return overrides
