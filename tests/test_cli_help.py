"""``umibridge <command> --help``: no Python source in it, and each flag's description beside the flag.

draccus (0.11.6) finds a field's help by scanning the class source line by line: the first line that looks
like ``name: type`` is taken as the field, then an inline ``#`` comment, the string literal below it or the
comments above it are the help. A Google ``Attributes:`` entry in the class docstring (``dry_run: force the
simulated backend.``) looks like a field line, so draccus took the docstring's next lines -- up to the next
triple quote, i.e. the class body -- as the help of ``--device``, and the class docstring became one block
above the flags. The configs now document each field with the string literal right below it (one source:
the class docstring has no ``Attributes:`` section), which is what these tests hold them to.
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import importlib.machinery
import inspect
import io
import re
import sys
import textwrap
import typing

import draccus
import pytest
from draccus.wrappers import docstring as draccus_docstring

from umibridge import cli
from umibridge.converters.config_convert import RAW_FOLDERS
from umibridge.study import STUDIES

FORMS = [[name] for name in cli.COMMANDS]
FORMS += [["convert", source] for source in ("all", *RAW_FOLDERS)] + [["study", name] for name in STUDIES]
FORMS += [["features", "pull"]]
"""Every registered subcommand, plus the ones that choose a config by their first argument."""

SOURCE = re.compile(r"\bdef |\bself\.|\bfield\(|\braise |__post_init__|\bimport ")



def _run_help(form: list[str]) -> tuple[int, str, list[type]]:
    """Run ``umibridge <form> --help`` in-process: (exit status, stdout + stderr, the draccus config classes)."""
    parsed: list[type] = []
    real_parse = draccus.parse

    def recording_parse(config_class, *args, **kwargs):
        parsed.append(config_class)
        return real_parse(config_class, *args, **kwargs)

    out = io.StringIO()
    draccus.parse = recording_parse
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            try:
                rc = cli.main([*form, "--help"])
            except SystemExit as e:  # argparse's --help
                rc = e.code
    finally:
        draccus.parse = real_parse
    return int(rc or 0), out.getvalue(), parsed


@pytest.fixture(scope="module")
def helps() -> dict[str, tuple[int, str, list[type]]]:
    return {" ".join(form): _run_help(form) for form in FORMS}


def field_docstrings(cls: type) -> dict[str, str]:
    """``{field: description}`` of the documented dataclass fields (own and inherited, the subclass winning),
    whitespace-folded: the ``#`` comment on the field's line, else the string literal right below it (draccus'
    order)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not klass.__module__.startswith("umibridge") or not dataclasses.is_dataclass(klass):
            continue
        source = textwrap.dedent(inspect.getsource(klass))
        lines = source.splitlines()
        body = ast.parse(source).body[0].body
        for stmt, nxt in zip(body, [*body[1:], None], strict=True):
            if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
                continue
            code_end = ast.get_source_segment(source, stmt).splitlines()[-1]
            comment = lines[stmt.end_lineno - 1].rsplit(code_end, 1)[-1].strip()
            if comment.startswith("#"):
                docs[stmt.target.id] = " ".join(comment[1:].split())
            elif (isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                  and isinstance(nxt.value.value, str)):
                docs[stmt.target.id] = " ".join(nxt.value.value.split())
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in docs.items() if k in names}


def config_classes(cls: type, seen: set[type] | None = None) -> set[type]:
    """``cls`` and every umibridge dataclass nested in it (fields, ``X | None``, draccus choice subclasses)."""
    seen = set() if seen is None else seen
    if cls in seen:
        return seen
    seen.add(cls)
    for registered in getattr(cls, "_choice_registry", {}).values():
        config_classes(registered, seen)
    for hint in typing.get_type_hints(cls).values():
        for t in (hint, *typing.get_args(hint)):
            if dataclasses.is_dataclass(t):
                config_classes(t, seen)
    return seen


def _flag_help(text: str, flag: str) -> str | None:
    """The help argparse printed beside ``--flag`` (its lines joined), or None when the flag is not listed."""
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("  --") and line.strip().split(" ", 1)[0] == f"--{flag}":
            after_metavar = re.split(r"\s{2,}", line.strip()[len(flag) + 2:].strip(), maxsplit=1)
            block = after_metavar[1:]  # argparse puts 2+ spaces between the metavar and the help
            for nxt in lines[i + 1:]:
                if not nxt.startswith("    "):  # the next flag ("  --x") or group
                    break
                block.append(nxt)
            return " ".join(" ".join(block).split())
    return None


def _squeeze(text: str) -> str:
    return "".join(text.split())  # argparse wraps inside hyphenated words and paths: compare without spaces


def test_every_registered_subcommand_is_covered():
    assert {form[0] for form in FORMS} == set(cli.COMMANDS)


@pytest.mark.parametrize("form", FORMS, ids=" ".join)
def test_help_exits_0_without_source(helps, form):
    rc, text, _ = helps[" ".join(form)]
    assert rc == 0, text
    assert text.strip(), "no help printed"
    leaked = [line for line in text.splitlines() if SOURCE.search(line)]
    assert leaked == [], "Python source in --help:\n" + "\n".join(leaked)
    assert "Attributes:" not in text


@pytest.mark.parametrize("form", FORMS, ids=" ".join)
def test_each_documented_flag_shows_its_description(helps, form):
    rc, text, parsed = helps[" ".join(form)]
    if not parsed:
        pytest.skip("no draccus config (a usage line of its own)")
    cls = parsed[0]
    docs = field_docstrings(cls)
    assert docs, f"{cls.__name__} documents none of its fields"
    hints = typing.get_type_hints(cls)
    for name, doc in docs.items():
        if any(dataclasses.is_dataclass(t) for t in (hints[name], *typing.get_args(hints[name]))):
            # a nested config (--name.*): its docstring is the description of its group of flags
            assert f"['{name}']:\n  {doc[:40]}" in " ".join(text.split(" ")), f"--{name}.*: no group description"
            continue
        shown = _flag_help(text, name)
        assert shown is not None, f"--{name} is not listed"
        assert _squeeze(shown).startswith(_squeeze(doc)), f"--{name}: {shown!r} is not {doc!r}"


def test_draccus_reads_every_field_docstring_of_every_cli_config(helps):
    """Nested and inherited configs too: the help draccus resolves for a field is that field's own docstring."""
    classes: set[type] = set()
    for _, _, parsed in helps.values():
        for cls in parsed:
            config_classes(cls, classes)
    ours = sorted((c for c in classes if c.__module__.startswith("umibridge")),
                  key=lambda c: c.__qualname__)
    assert len(ours) >= 15, [c.__name__ for c in ours]
    problems = []
    for cls in ours:
        if "Attributes:" in (cls.__doc__ or ""):
            problems.append(f"{cls.__name__}: an Attributes section (document each field below it instead)")
        docs = field_docstrings(cls)
        for f in dataclasses.fields(cls):
            found = draccus_docstring.get_preferred_help_text(draccus_docstring.get_attribute_docstring(cls, f.name))
            if found and SOURCE.search(found):
                problems.append(f"{cls.__name__}.{f.name}: source in its help: {found[:80]!r}")
            if f.name in docs and " ".join((found or "").split()) != docs[f.name]:
                problems.append(f"{cls.__name__}.{f.name}: draccus shows {found!r}, the docstring is {docs[f.name]!r}")
    assert problems == [], "\n".join(problems)


# ----------------------------------------------------------------------------- train-lam's optional loggers
def _lam_config(tmp_path, **kw):
    from umibridge.lam.config_lam import LamTrainConfig

    return LamTrainConfig(features=str(tmp_path / "features"), datasets=tmp_path / "datasets", pairs=None,
                          filter=tmp_path / "filter", out=tmp_path / "run", **kw)


@pytest.mark.parametrize("flag", ["tensorboard", "wandb"])
def test_a_logger_that_is_not_installed_is_a_config_error_naming_its_extra(tmp_path, monkeypatch, flag):
    from umibridge.config import ConfigError

    monkeypatch.setitem(sys.modules, flag, None)  # importlib.util.find_spec(flag) is then None: not installed
    cfg = _lam_config(tmp_path, **{flag: True})  # still builds: eval-lam rebuilds a run's config from config.json
    with pytest.raises(ConfigError, match=re.escape(f"pip install 'umibridge[{flag}]'")):
        cfg.check_loggers()
    _lam_config(tmp_path).check_loggers()  # off: nothing to install


def test_an_installed_logger_passes_the_check(tmp_path, monkeypatch):
    fake = type(sys)("tensorboard")
    fake.__spec__ = importlib.machinery.ModuleSpec("tensorboard", None)
    monkeypatch.setitem(sys.modules, "tensorboard", fake)
    _lam_config(tmp_path, tensorboard=True).check_loggers()


def test_train_lam_tensorboard_without_the_package_exits_2_before_any_io(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tensorboard", None)
    out = tmp_path / "run"
    rc = cli.main(["train-lam", "--tensorboard", "true", "--features", str(tmp_path / "features"), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "pip install 'umibridge[tensorboard]'" in err and "Traceback" not in err
    assert not out.exists()


def test_the_extras_install_the_loggers():
    import tomllib
    from pathlib import Path

    extras = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    for flag in ("tensorboard", "wandb"):
        assert any(re.match(rf"{flag}\b", dep) for dep in extras[flag]), extras.get(flag)


def test_the_tensorboard_logger_flushes_every_record(tmp_path, monkeypatch):
    """The writer is never closed: each record is flushed, or a run shorter than its 120 s flush logs nothing."""
    from umibridge.lam import train

    events: list = []

    class FakeWriter:
        def __init__(self, logdir):
            events.append(("open", logdir))

        def add_scalar(self, tag, value, step):
            events.append((tag, value, step))

        def flush(self):
            events.append("flush")

    fake = type(sys)("torch.utils.tensorboard")
    fake.SummaryWriter = FakeWriter
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    (log,) = train._optional_loggers(_lam_config(tmp_path, tensorboard=True), tmp_path / "run")
    log({"step": 10, "total": 0.5})
    log({"step": 20, "total": 0.25})
    assert events == [("open", str(tmp_path / "run" / "tensorboard")), ("total", 0.5, 10), "flush",
                      ("total", 0.25, 20), "flush"]
