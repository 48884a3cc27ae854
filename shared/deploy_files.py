"""Where the deployment files are, inside the repository and in an installed package.

The ``deploy/`` folder ships with the package (pyproject: it is installed beside ``shared/``, as in the
repository), so ``deploy/sim.toml`` and ``deploy/cell.toml`` are found from anywhere:

- a path that exists (absolute, or relative to the current directory) is used as given;
- a relative ``deploy/<file>`` that does not exist here falls back to the packaged ``deploy/<file>``;
- otherwise the error names every place that was looked at, and how to get a copy (`flexcell init DIR`).

An installed package's deploy/ is read-only in spirit: its relative ``data_dir`` (var/sim) resolves under
the user's data directory (:func:`installed_data_root`), not inside site-packages.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from shared.errors import ConfigError

PACKAGED = Path(__file__).resolve().parent.parent / "deploy"


def packaged_deploy_dir() -> Path:
    return PACKAGED


def installed_data_root() -> Path:
    """Where the packaged deployments keep their relative data_dir (var/sim): the user's data directory
    (``$XDG_DATA_HOME/flexcell``, default ``~/.local/share/flexcell``), the same for every process of a cell
    whatever its working directory. A deploy/ of one's own (`flexcell init DIR`) keeps it beside itself."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "flexcell"


def is_installed_copy(path: Path) -> bool:
    """Whether ``path`` is in the deploy/ of an installed package (not of a source checkout, whose
    deploy/ sits beside pyproject.toml); its relative data_dir then resolves against the current directory."""
    try:
        Path(path).resolve().relative_to(PACKAGED)
    except ValueError:
        return False
    return not (PACKAGED.parent / "pyproject.toml").exists()


def resolve_deploy_path(path: str | Path, what: str = "deployment file") -> Path:
    p = Path(path)
    if p.exists():
        return p
    looked = [p.resolve()]
    if not p.is_absolute() and p.parts and p.parts[0] == "deploy":
        candidate = PACKAGED.joinpath(*p.parts[1:])
        if candidate.exists():
            return candidate
        looked.append(candidate)
    where = ", ".join(str(x) for x in looked)
    raise ConfigError(f"{what} {p} does not exist (looked in {where}); `flexcell init DIR` writes a starting "
                      f"deploy/ to edit")


def init_deploy(target: str | Path, *, force: bool = False) -> list[Path]:
    """Copy the packaged ``deploy/`` to ``<target>/deploy``; refuses to overwrite unless ``force``."""
    dst = Path(target) / "deploy"
    if not PACKAGED.is_dir():
        raise ConfigError(f"this installation has no packaged deploy/ (looked in {PACKAGED})")
    files = [f for f in sorted(PACKAGED.rglob("*")) if f.is_file() and "__pycache__" not in f.parts
             and f.suffix not in (".py", ".pyc")]
    existing = [dst / f.relative_to(PACKAGED) for f in files if (dst / f.relative_to(PACKAGED)).exists()]
    if existing and not force:
        raise ConfigError(f"{dst} already has {len(existing)} of these files (e.g. {existing[0]}); "
                          f"expected an empty place, or pass --force to overwrite")
    written = []
    for f in files:
        out = dst / f.relative_to(PACKAGED)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(f, out)
        except OSError as exc:
            raise ConfigError(f"cannot write {out}: {exc.strerror or exc}") from None
        written.append(out)
    return written
