"""Configs and MJCF ship inside the package, so a regular install runs from any directory;
the startup line says which physics backend the run uses."""

from __future__ import annotations

import importlib.util
import tomllib
from pathlib import Path

import mujoco
import pytest

from iil_jax import config as config_lib
from iil_jax import resources, train
from iil_jax.envs import scene

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
CHECKOUT_CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))


def test_pyproject_ships_configs_assets_and_every_subpackage():
    setuptools = PYPROJECT["tool"]["setuptools"]
    assert setuptools["package-dir"] == {"iil_jax.configs": "configs", "iil_jax.assets": "assets"}
    assert setuptools["package-data"]["iil_jax.configs"] == ["*.yaml"]
    assert setuptools["package-data"]["iil_jax.assets"] == ["*.xml"]
    # the package list is explicit (the mapped folders cannot be found by packages.find)
    on_disk = {
        ".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "iil_jax").rglob("__init__.py")
    }
    assert on_disk | {"iil_jax.configs", "iil_jax.assets"} == set(setuptools["packages"])


def test_the_installed_package_holds_the_configs_and_assets():
    """Through the package resources when the install has the mapping (any install made from
    this pyproject.toml); an editable install made before it falls back to the checkout."""
    if importlib.util.find_spec("iil_jax.configs") is None:
        pytest.skip("editable install predates iil_jax.configs: reinstall (pip install -e .)")
    for package, folder in (("iil_jax.configs", "configs"), ("iil_jax.assets", "assets")):
        packaged = Path(importlib.util.find_spec(package).origin).parent
        assert packaged.samefile(resources._package_dir(package, folder))
    assert resources.configs_dir() / "default.yaml" == train.DEFAULT_CONFIG


@pytest.mark.parametrize("path", CHECKOUT_CONFIGS, ids=lambda p: p.stem)
def test_every_config_is_found_by_name_and_loads(path):
    assert path.stem in resources.config_names()
    for name in (path.stem, path.name, f"configs/{path.name}"):
        found = resources.config_path(name)
        assert found.read_bytes() == path.read_bytes(), name
    config_lib.load_config(resources.config_path(path.stem))  # valid, as shipped


def test_a_config_path_that_exists_wins_and_an_unknown_name_is_reported(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "qc_fql.yaml").write_text("train: {seed: 7}\n")
    assert resources.config_path("qc_fql.yaml") == Path("qc_fql.yaml")  # the user's file
    assert resources.config_path("qc_fql") == resources.configs_dir() / "qc_fql.yaml"
    with pytest.raises(config_lib.ConfigError, match="no_such_method"):
        config_lib.load_config(resources.config_path("no_such_method"))


def test_the_scene_mjcf_and_its_include_load_from_the_package():
    assert resources.assets_dir() / "window_scene.xml" == scene.SCENE_XML
    for xml in sorted((ROOT / "assets").glob("*.xml")):
        assert (resources.assets_dir() / xml.name).read_bytes() == xml.read_bytes()
    model = mujoco.MjSpec.from_file(str(scene.SCENE_XML)).compile()  # <include> iiwa14.xml
    assert model.njnt > 7 and model.ngeom > 0


class _Device:
    def __init__(self, platform, device_kind):
        self.platform, self.device_kind = platform, device_kind


@pytest.mark.parametrize(
    ("platform", "kind", "impl", "warp", "expect"),
    [
        ("cpu", "cpu", "jax", False, "impl=jax on cpu (install .[warp] and use an NVIDIA GPU"),
        ("cpu", "cpu", "jax", True, "impl=jax on cpu (impl=warp needs an NVIDIA GPU)"),
        ("gpu", "NVIDIA H100 80GB HBM3", "jax", True, "--set env.impl=warp is several times"),
        ("gpu", "NVIDIA H100 80GB HBM3", "jax", False, "(install .[warp] for impl=warp"),
        ("gpu", "NVIDIA H100 80GB HBM3", "warp", True, "impl=warp on gpu (NVIDIA H100 80GB HBM3)"),
        ("cpu", "cpu", "warp", True, "impl=warp on cpu (MuJoCo Warp is meant for NVIDIA GPUs"),
    ],
)
def test_the_startup_line_names_backend_device_and_the_faster_option(
    monkeypatch, platform, kind, impl, warp, expect
):
    from mujoco.mjx import warp as mjx_warp

    monkeypatch.setattr(train.jax, "devices", lambda: [_Device(platform, kind)])
    monkeypatch.setattr(mjx_warp, "WARP_INSTALLED", warp)
    monkeypatch.setattr(mjx_warp, "mujoco_warp", object() if warp else None)
    line = train.physics_line(impl)
    assert line.startswith("physics: ") and expect in line, line
