"""The package stands alone: vendor config and card templates ship inside it, and no import circles."""

from __future__ import annotations

import ast
import hashlib
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import umibridge
from umibridge.cards import load_template
from umibridge.config import ConfigError
from umibridge.converters import make_config
from umibridge.converters.cli import main as convert_main
from umibridge.robots.marvin.kinematics import (
    KINEMATICS_CONFIG_ENV,
    KinematicsConfigError,
    MarvinKinematics,
    default_kinematics_config,
    packaged_kinematics_config,
)

PACKAGE = Path(umibridge.__file__).resolve().parent
REPO = PACKAGE.parent
CCS_M6_SHA256 = "9be5841f68019d2734209a423961b29783d092cc7580d6677d6a62e25b295888"  # the vendor's file, unmodified
VENDOR_FILES = ("ccs_m6.MvKDCfg", "LICENSE", "NOTICE")
CARD_KINDS = ("egodex", "hifi_umi", "marvin_teleop", "feature_shards", "ego_umi_pairs")


def test_packaged_kinematics_config_is_found_from_a_bare_clone(monkeypatch, tmp_path):
    """No override and a HOME with nothing in it: the config inside the package is used, and it loads."""
    monkeypatch.delenv(KINEMATICS_CONFIG_ENV, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    path = default_kinematics_config()
    assert path == packaged_kinematics_config()
    assert path.resolve().is_relative_to(PACKAGE)
    assert hashlib.sha256(path.read_bytes()).hexdigest() == CCS_M6_SHA256
    for name in VENDOR_FILES:  # the Apache-2.0 LICENSE and NOTICE travel beside the vendor's file
        assert (path.parent / name).is_file()
    kin = MarvinKinematics(path)
    assert kin.fk("left", [0.0] * 7).shape == (4, 4)


def test_kinematics_config_override(monkeypatch, tmp_path):
    copy = tmp_path / "mine.MvKDCfg"
    shutil.copy(packaged_kinematics_config(), copy)
    monkeypatch.setenv(KINEMATICS_CONFIG_ENV, str(copy))
    assert default_kinematics_config() == copy
    monkeypatch.setenv(KINEMATICS_CONFIG_ENV, str(tmp_path / "absent.MvKDCfg"))
    with pytest.raises(KinematicsConfigError, match="absent.MvKDCfg is not a file"):
        default_kinematics_config()


def test_card_templates_are_packaged():
    for kind in CARD_KINDS:
        assert "{{" in load_template(kind)


def test_wheel_carries_the_package_data(tmp_path):
    """setuptools' own build of a copy of the source tree holds the vendor config and every card template."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    shutil.copytree(PACKAGE, src / "umibridge", ignore=shutil.ignore_patterns("__pycache__"))
    build = "from setuptools import build_meta; print(build_meta.build_wheel('dist'))"
    done = subprocess.run([sys.executable, "-c", build], cwd=src, capture_output=True, text=True, check=True)
    wheel = src / "dist" / done.stdout.strip().splitlines()[-1]
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {f"umibridge/robots/marvin/vendor/{n}" for n in VENDOR_FILES}
    expected |= {f"umibridge/dataset_cards/{k}.md" for k in CARD_KINDS}
    assert expected <= names, sorted(expected - names)


def test_an_unknown_convert_option_is_named(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown egodex config option\(s\) \['resolutoin'\]; valid: .*'resolution'"):
        make_config("egodex", tmp_path, tmp_path / "out", resolutoin="64x64")
    with pytest.raises(SystemExit):  # `convert all`: draccus refuses the flag, naming it
        convert_main(["all", "--src", str(tmp_path), "--out", str(tmp_path / "out"), "--resolutoin", "64x64"])
    assert not (tmp_path / "out").exists()
    marvin_only = make_config("marvin", tmp_path, tmp_path / "out", kinematics_config=packaged_kinematics_config())
    assert marvin_only.kinematics_config == packaged_kinematics_config()
    with pytest.raises(ConfigError, match="absent.MvKDCfg is not a file"):
        make_config("marvin", tmp_path, tmp_path / "out", kinematics_config=tmp_path / "absent.MvKDCfg")


def _import_graph() -> dict[str, set[str]]:
    """Module -> the umibridge modules it imports, from every import statement (module level or in a function).

    ``from pkg import name`` points at ``pkg.name`` when that is a module, else at ``pkg``. The implicit
    import of a module's own parent packages is left out: Python runs a package's ``__init__`` before
    any of its modules, so that edge is the language's, not a design choice.
    """
    modules = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(REPO).with_suffix("").parts)
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = {}
    for name, path in modules.items():
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                deps |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
                deps |= {f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names}
        graph[name] = {d for d in deps if d in modules and d != name}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def _subpackage(module: str) -> str:
    return ".".join(module.split(".")[:2])  # umibridge.synth.render -> umibridge.synth


def test_no_import_cycle_between_modules():
    assert _cycles(_import_graph()) == []


def test_no_import_cycle_between_subpackages():
    graph: dict[str, set[str]] = {}
    for module, deps in _import_graph().items():
        graph.setdefault(_subpackage(module), set()).update(_subpackage(d) for d in deps)
    for package, deps in graph.items():
        deps.discard(package)
    assert _cycles(graph) == []


def _third_party_imports() -> set[str]:
    """Top-level modules the package imports (at module level or inside functions), outside the stdlib."""
    found = set()
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add(node.module.split(".")[0])
    return {m for m in found if m not in sys.stdlib_module_names and m not in ("umibridge", "__future__")}


def test_the_dependency_list_matches_the_imports():
    """Every distribution the package imports is declared in pyproject.toml, and every declared one is imported.

    Optional ones (ray, wandb, tensorboard) are imported only behind their flags and live in extras or nowhere.
    """
    import importlib.metadata
    import re
    import tomllib

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    declared = {re.split(r"[\[<>=!~; ]", d, maxsplit=1)[0].lower().replace("_", "-") for d in project["dependencies"]}
    optional = {re.split(r"[\[<>=!~; ]", d, maxsplit=1)[0].lower().replace("_", "-")
                for deps in project["optional-dependencies"].values() for d in deps}
    by_module = importlib.metadata.packages_distributions()
    imported = {}
    for module in _third_party_imports():
        dists = {d.lower().replace("_", "-") for d in by_module.get(module, [])}
        imported[module] = dists
    undeclared = {m: d for m, d in imported.items() if d and not d & (declared | optional)}
    unknown = sorted(m for m, d in imported.items() if not d and m not in ("wandb", "tensorboard"))
    assert undeclared == {} and unknown == [], (undeclared, unknown)
    used = set().union(*imported.values())
    unused = sorted(declared - used)
    assert unused == [], f"declared but never imported: {unused}"
