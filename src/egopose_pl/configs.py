"""The YAML configs shipped in the package (egopose_pl/conf/; conf/ at the top of a checkout links to them), and
`--config NAME`: a shipped config by name (`heatmap_cpu`, `data/synthetic`, `trainer/ddp.yaml`) from any working
directory, a wheel install included."""

from __future__ import annotations

import re
from pathlib import Path

from .errors import InputError

CONF = Path(__file__).resolve().parent / "conf"
_NAME = re.compile(r"[\w.-]+(/[\w.-]+)*")  # a config name or relative path (not inline YAML / JSON)


def shipped_config(name: str) -> Path | None:
    """conf/NAME or conf/NAME.yaml when the package ships it, else None."""
    for candidate in (CONF / name, CONF / f"{name}.yaml"):
        if candidate.is_file() and candidate.resolve().is_relative_to(CONF):
            return candidate
    return None


def conf_path(name: str) -> str:
    """The path of a shipped config (`lifting_cpu.yaml`, `data/synthetic.yaml`); FileNotFoundError naming it."""
    path = shipped_config(name)
    if path is None:
        raise FileNotFoundError(f"config {CONF / name} not found")
    return str(path)


def shipped_names() -> list[str]:
    """Every shipped config as `--config` takes it: `heatmap_cpu`, `data/synthetic`, ..."""
    return sorted(str(p.relative_to(CONF).with_suffix("")) for p in CONF.rglob("*.yaml"))


def expand_config_names(argv: list[str]) -> list[str]:
    """`argv` with each `--config VALUE` / `-c VALUE` / `--config=VALUE` whose VALUE is no file but a shipped
    config's name replaced by that config's path. A VALUE that looks like a path, is no file and no shipped name
    is an InputError listing the shipped names; inline YAML is left as it is."""
    out, i = [], 0
    while i < len(argv):
        arg = argv[i]
        flag, value = (arg.split("=", 1) if arg.startswith("--config=") else (arg, None))
        if flag in ("--config", "-c") and value is None and i + 1 < len(argv):
            value, i = argv[i + 1], i + 1
        if flag in ("--config", "-c") and value is not None:
            out += ["--config", _config_file(value)]
        else:
            out.append(arg)
        i += 1
    return out


def _config_file(value: str) -> str:
    if Path(value).is_file() or not _NAME.fullmatch(value):
        return value
    shipped = shipped_config(value)
    if shipped is None:
        raise InputError(f"--config {value}: no such file and no shipped config of that name (shipped: "
                         f"{', '.join(shipped_names())})")
    return str(shipped)
