"""Where the method configs (`configs/*.yaml`) and the scene's MJCF (`assets/*.xml`) are.

pyproject.toml ships the checkout's top-level `configs/` and `assets/` inside the package, as
`iil_jax.configs` and `iil_jax.assets`: a regular install reads them from the installed package,
an editable one from the checkout. An editable install made before that mapping existed (or a
checkout put on `sys.path` without installing) has no such packages; the files are then read
from the folders beside `iil_jax/`.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

_CHECKOUT = Path(__file__).resolve().parents[1]


def _package_dir(package: str, folder: str) -> Path:
    try:
        root = importlib.resources.files(package)
    except ModuleNotFoundError:
        root = _CHECKOUT / folder
    # MuJoCo reads the MJCF (and its <include>) from disk, so a real directory is needed
    if not isinstance(root, Path) or not root.is_dir():
        raise FileNotFoundError(
            f"iil_jax's {folder}/ is missing ({root}); reinstall iil_jax (pip install .)"
        )
    return root


def configs_dir() -> Path:
    """The folder of the method configs (`<method>.yaml`)."""
    return _package_dir("iil_jax.configs", "configs")


def assets_dir() -> Path:
    """The folder of the MJCF files (`window_scene.xml` includes `iiwa14.xml`)."""
    return _package_dir("iil_jax.assets", "assets")


def config_names() -> list[str]:
    """The packaged configs' names, e.g. ['bc', 'default', ..., 'qc_fql']."""
    return sorted(p.stem for p in configs_dir().glob("*.yaml"))


def config_path(name: str | Path) -> Path:
    """A config file as `--config` names it: a path to an existing file is taken as it is;
    otherwise a packaged config's name (`qc_fql`, `qc_fql.yaml` or `configs/qc_fql.yaml`)
    resolves to that packaged file, from any directory. Anything else comes back unchanged, for
    the config loader to report as missing."""
    path = Path(name)
    if path.is_file():
        return path
    bare = path.parent == Path(".") or path.parent == Path("configs")
    if bare and path.suffix in ("", ".yaml"):
        packaged = configs_dir() / f"{path.stem}.yaml"
        if packaged.is_file():
            return packaged
    return path
