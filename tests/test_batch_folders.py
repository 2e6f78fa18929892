"""`jaxik batch` never writes into its input: an output folder that is the library, or holds
it, is refused before any work; output folders of earlier runs inside the library are never
read as clips."""

from __future__ import annotations

import pytest

import jaxik
from jaxik.batch import FK, run
from jaxik.examples import default_character


@pytest.fixture()
def library(tmp_path):
    lib = tmp_path / "lib"
    (lib / "walks").mkdir(parents=True)
    c = default_character(20, 30.0)
    jaxik.save_bvh(lib / "a.bvh", c.skeleton, c.motion)
    jaxik.save_bvh(lib / "walks" / "b.bvh", c.skeleton, c.motion[0:12])
    return lib


def _snapshot(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("where", ["the library", "its parent"])
def test_an_output_folder_over_the_inputs_is_refused_before_any_work(library, where, capsys):
    out = library if where == "the library" else library.parent
    before = _snapshot(library.parent)
    with pytest.raises(ValueError, match="output folder .* (is the library|contains the library)"):
        run(FK(), library, out)
    assert _snapshot(library.parent) == before
    # the command line says the same, without a traceback, and exits non-zero
    code = jaxik.cli.main(["batch", "fk", str(library), str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code != 0 and "output folder" in err and "Traceback" not in err
    assert _snapshot(library.parent) == before


def test_output_folders_inside_the_library_are_never_read_as_clips(library):
    first = run(FK(), library, library / "fk")
    assert first.done == 2 and not first.failed
    # a second run to another folder inside the library: the first run's outputs (its
    # manifest says what they are) are not clips, nor are this run's own
    second = run(FK(), library, library / "fk_v2")
    assert second.done == 2 and not second.failed
    assert sorted(p.name for p in (library / "fk_v2").rglob("*.npz")) == ["a.bvh.npz", "b.bvh.npz"]
    # a stopped run leaves only its journal: still an output folder
    (library / "fk" / "manifest.json").unlink()
    (library / "fk" / "index.json").unlink()
    (library / "fk" / "manifest.journal").write_text("")
    (library / "fk" / "copy.bvh").write_bytes((library / "a.bvh").read_bytes())
    third = run(FK(), library, library / "fk_v3")
    assert third.done == 2
    # a folder of clips that merely holds a file named index.json is still read
    (library / "walks" / "index.json").write_text('{"title": "my walks"}')
    assert run(FK(), library, library / "fk_v4").done == 2


def test_include_exclude_and_dry_run(library, tmp_path, capsys):
    from jaxik.batch import plan

    out = tmp_path / "out"
    assert plan(FK(), library, out) == [("a.bvh", "run"), ("walks/b.bvh", "run")]
    assert plan(FK(), library, out, exclude=["walks/*"]) == [
        ("a.bvh", "run"),
        ("walks/b.bvh", "skip: excluded by 'walks/*'"),
    ]
    assert plan(FK(), library, out, include=["walks/*"])[0] == (
        "a.bvh",
        "skip: matches no --include pattern",
    )
    s = run(FK(), library, out, include=["walks/*"])
    assert s.done == 1 and sorted(p.name for p in out.rglob("*.npz")) == ["b.bvh.npz"]
    # a dry run writes nothing, and with --resume says what is done already
    code = jaxik.cli.main(["batch", "fk", str(library), str(out), "--dry-run", "--resume"])
    printed = capsys.readouterr().out
    assert code == 0
    assert "walks/b.bvh: skip: done before, same content and settings" in printed
    assert "a.bvh: run" in printed and "1 of 2 clips would run" in printed
    assert sorted(p.name for p in out.rglob("*.npz")) == ["b.bvh.npz"]
    fresh = tmp_path / "fresh"
    assert jaxik.cli.main(["batch", "fk", str(library), str(fresh), "--dry-run"]) == 0
    assert not fresh.exists()
