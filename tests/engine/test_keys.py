"""Cache keys: canonical parameters, code versions through the AST."""

from __future__ import annotations

import os
import sys
import textwrap

import pytest

from ctflow import keys


def test_equal_floats_give_one_key():
    a = keys.stage_key("t", "1", {"cutoff": 0.30, "n": 1.0}, {})
    b = keys.stage_key("t", "1", {"n": 1, "cutoff": 0.3}, {})
    assert a == b


@pytest.mark.parametrize("change", [
    ("task", "u"), ("version", "2"), ("params", {"cutoff": 0.31}), ("inputs", {"input": "abc"}),
    ("extra", {"chunks": [1, 2, 3]}),
])
def test_every_part_changes_the_key(change):
    base = {"task": "t", "version": "1", "params": {"cutoff": 0.3}, "inputs": {}, "extra": {}}
    ref = keys.stage_key(base["task"], base["version"], base["params"], base["inputs"], base["extra"])
    base[change[0]] = change[1]
    assert keys.stage_key(base["task"], base["version"], base["params"], base["inputs"], base["extra"]) != ref


def test_key_parts_decode_back():
    parts = keys.key_parts("t", "1+abc", {"b": 2, "a": 0.5}, {"input": "k"}, {"chunks": [2]})
    assert parts["params"] == {"a": 0.5, "b": 2}
    assert keys.stage_key("t", "1+abc", {"b": 2, "a": 0.5}, {"input": "k"}, {"chunks": [2]}) == keys.hash_struct(
        [parts["tag"], parts["task"], parts["code_version"], parts["params"], parts["inputs"], parts["extra"]]
    )


def test_unhashable_values_are_refused():
    with pytest.raises(TypeError, match="cannot hash"):
        keys.canonical({"a": object()})


def _write(path, text):
    path.write_text(textwrap.dedent(text))
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10_000_000))


@pytest.fixture
def package(tmp_path, monkeypatch):
    root = tmp_path / "pkgroot"
    pkg = root / "kvpkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    _write(pkg / "helper.py", '''
        def h():
            return 1
    ''')
    _write(pkg / "stage.py", '''
        """The stage."""
        from .helper import h

        def run(ctx):
            # a comment
            return h()
    ''')
    monkeypatch.syspath_prepend(str(root))
    yield pkg
    for name in list(sys.modules):
        if name.startswith("kvpkg"):
            del sys.modules[name]


def test_docstrings_and_comments_do_not_change_the_code_version(package):
    v1 = keys.code_version("1", "kvpkg.stage")
    _write(package / "stage.py", '''
        """The stage, now documented at length."""
        from .helper import h

        def run(ctx):
            """Run it."""
            return h()   # the same code
    ''')
    assert keys.code_version("1", "kvpkg.stage") == v1


def test_code_edits_change_the_code_version(package):
    v1 = keys.code_version("1", "kvpkg.stage")
    _write(package / "stage.py", '''
        from .helper import h

        def run(ctx):
            return h() + 1
    ''')
    assert keys.code_version("1", "kvpkg.stage") != v1


def test_helper_module_edits_change_the_code_version(package):
    v1 = keys.code_version("1", "kvpkg.stage")
    assert set(keys.module_closure("kvpkg.stage")) == {"kvpkg.stage", "kvpkg.helper"}
    _write(package / "helper.py", '''
        def h():
            return 2
    ''')
    assert keys.code_version("1", "kvpkg.stage") != v1


def test_lazily_imported_modules_are_part_of_the_code_version(package):
    """A module bound by lazy_module("...") (imported on first use) counts as imported."""
    _write(package / "lazy.py", '''
        def lazy_module(name):
            import importlib
            return importlib.import_module(name)
    ''')
    _write(package / "kernel.py", '''
        def k():
            return 1
    ''')
    _write(package / "stage.py", '''
        from .lazy import lazy_module

        kernel = lazy_module("kvpkg.kernel")

        def run(ctx):
            return kernel.k()
    ''')
    assert "kvpkg.kernel" in set(keys.module_closure("kvpkg.stage"))
    v1 = keys.code_version("1", "kvpkg.stage")
    _write(package / "kernel.py", '''
        def k():
            return 2
    ''')
    assert keys.code_version("1", "kvpkg.stage") != v1


def test_declared_version_is_part_of_the_code_version(package):
    assert keys.code_version("1", "kvpkg.stage") != keys.code_version("2", "kvpkg.stage")


def test_code_versions_are_cached_by_file_stat(package, tmp_path, monkeypatch):
    # a fresh process reads each unchanged file's digest from the cache file,
    # and parses a file again as soon as its stat changes
    import json

    monkeypatch.setenv("CTFLOW_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(keys, "_CODE_CACHE", keys._CodeCache())
    v1 = keys.code_version("1", "kvpkg.stage")
    cache_file = tmp_path / "cache" / keys.CODE_CACHE_FILE
    doc = json.loads(cache_file.read_text())
    entry = doc["files"][str(package / "helper.py")]
    assert entry["module"] == "kvpkg.helper" and len(entry["digest"]) == 64

    entry["digest"] = "0" * 64  # what the next process will believe, as long as the stat holds
    cache_file.write_text(json.dumps(doc))
    monkeypatch.setattr(keys, "_CODE_CACHE", keys._CodeCache())
    assert keys.module_closure("kvpkg.stage")["kvpkg.helper"] == "0" * 64
    assert keys.code_version("1", "kvpkg.stage") != v1

    _write(package / "helper.py", '''
        def h():
            return 1
    ''')  # the same text, a new modification time: parsed again
    monkeypatch.setattr(keys, "_CODE_CACHE", keys._CodeCache())
    assert keys.code_version("1", "kvpkg.stage") == v1


def test_an_unwritable_cache_directory_is_skipped(package, tmp_path, monkeypatch):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")
    monkeypatch.setenv("CTFLOW_CACHE_DIR", str(blocker / "cache"))
    monkeypatch.setattr(keys, "_CODE_CACHE", keys._CodeCache())
    assert keys.code_version("1", "kvpkg.stage").startswith("1+")


def test_field_descriptions_do_not_change_the_code_version():
    """A parameter's description is documentation: adding or editing one keeps every key; a default does not."""
    plain = textwrap.dedent('''
        from pydantic import Field
        class P:
            x: int = 6
            y: int = Field(3, ge=1)
            z: list = Field(default_factory=list)
    ''')
    described = textwrap.dedent('''
        from pydantic import Field
        class P:
            x: int = Field(6, description="six")
            y: int = Field(3, ge=1, description=f"at least {1}")
            z: list = Field(default_factory=list, description="items")
    ''')
    assert keys.normalised_source(plain) == keys.normalised_source(described)
    assert keys.normalised_source(plain) != keys.normalised_source(described.replace("Field(6,", "Field(7,"))
    assert keys.normalised_source(plain) != keys.normalised_source(plain.replace("ge=1", "ge=2"))
