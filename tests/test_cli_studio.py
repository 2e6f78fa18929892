"""`jaxik studio` on the command line and `jaxik.studio.serve`: bad input fails before any
server starts, with one line naming the problem; the server binds loopback unless told."""

from __future__ import annotations

import socket

import pytest

from jaxik.cli import main

viser = pytest.importorskip("viser", reason="the studio extra (viser) is not installed")


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_bad_files_and_options_fail_with_one_line(tmp_path, capsys):
    code, _, err = run(capsys, "studio", str(tmp_path / "missing.bvh"))
    assert code == 2 and err.strip() == f"jaxik: error: no such file: {tmp_path / 'missing.bvh'}"
    bad = tmp_path / "broken.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 zero\n")
    code, _, err = run(capsys, "studio", str(bad))
    assert code == 2 and "broken.bvh:4:" in err and "OFFSET" in err, err
    assert len(err.strip().splitlines()) == 1
    code, _, err = run(capsys, "studio", str(tmp_path / "notes.txt"))
    assert code == 2 and "cannot open .txt files" in err, err
    code, _, err = run(capsys, "studio", "--port", "0")
    assert code == 2 and "--port must be 1 to 65535" in err
    code, _, err = run(capsys, "studio", "--max-upload-mb", "-1")
    assert code == 2 and "--max-upload-mb must be positive" in err


def test_serve_binds_loopback_and_warns_for_another_host(tmp_path):
    from jaxik.studio import serve

    said: list[str] = []
    view = serve(port=_free_port(), out=tmp_path, warm_up=False, block=False, log=said.append)
    try:
        assert view.server.get_host() == "127.0.0.1"
        assert not any("warning" in s for s in said)
        assert any(f":{view.server.get_port()}" in s for s in said)
    finally:
        view.server.stop()
    said.clear()
    view = serve(
        host="0.0.0.0",
        port=_free_port(),
        out=tmp_path,
        warm_up=False,
        block=False,
        log=said.append,
    )
    try:
        assert view.server.get_host() == "0.0.0.0"
        assert any("warning" in s and "0.0.0.0" in s for s in said), said
    finally:
        view.server.stop()


def test_gizmo_drags_go_through_the_view_to_the_document(tmp_path):
    """The view's drag path (what the gizmo calls) on a real server: an IK drag is one undo
    step ending at the last position; an FK drag turns the joint to the gizmo's rotation."""
    import numpy as np

    import jaxik
    from jaxik.studio import serve

    view = serve(port=_free_port(), out=tmp_path, warm_up=False, block=False, log=lambda s: None)
    try:
        doc = view.doc
        sk = doc.skeleton
        doc.set_frame(30)
        doc.select("LeftHand")
        hand = doc.display().positions[sk.index("LeftHand")].astype(np.float64)
        path = [hand + np.array([0.0, 0.02 * k, 0.01 * k]) for k in range(1, 6)]
        for k, p in enumerate(path):
            view.drag(tuple(p), end=k == len(path) - 1)
        assert doc.history.next_undo == "move LeftHand at frame 30"
        assert len(doc.history.undo_steps) == 1
        world = jaxik.fk(sk, doc.pose_at()).positions[sk.index("LeftHand")]
        np.testing.assert_allclose(np.asarray(world), path[-1], atol=1e-4)

        view.mode.value = view.mode.options[1]  # FK: rotate the joint
        doc.set_frame(60)  # a frame without IK targets (a target's solve would move the arm)
        doc.select("LeftForeArm")
        b = sk.index("LeftForeArm")
        shown = doc.display()
        turn = jaxik.quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.4)
        world_rot = np.asarray(jaxik.quat.multiply(turn, shown.rotations[b]))
        view.drag(tuple(shown.positions[b]), tuple(world_rot), end=True)
        after = doc.display()
        angle = jaxik.quat.angle_between(after.rotations[b], world_rot)
        assert float(angle) < 1e-4, float(angle)

        # a click on the scene: a ray from a camera through a joint selects that joint, a
        # ray that misses every joint selects nothing
        knee = doc.display().positions[sk.index("RightLeg")].astype(np.float64)
        eye = knee + np.array([2.0, 0.5, 3.0])
        assert view.scene.click(eye, knee - eye) == sk.index("RightLeg")
        assert doc.selection == "RightLeg"
        assert view.scene.click(eye, eye - knee) is None and doc.selection == "RightLeg"
        assert list(doc.pending) == ["LeftForeArm"] and not doc.targets[1:]
    finally:
        view.server.stop()


UPLOAD_LIMIT = 2**20


@pytest.fixture(scope="module")
def quiet(tmp_path_factory):
    """A studio on the walker without the background compile, its uploads limited to 1 MB,
    for the tests that leave its document as it was (one server start for them)."""
    from jaxik.studio import serve

    out = tmp_path_factory.mktemp("studio")
    view = serve(
        port=_free_port(), out=out, warm_up=False, block=False, log=lambda s: None,
        upload_limit=UPLOAD_LIMIT,
    )  # fmt: skip
    yield view
    view.server.stop()


def test_the_floor_follows_the_walker_and_the_status_is_never_stale(quiet):
    """The grid stays under the moving root at every frame (the camera of each tab moves
    with it when following is on, the default for a clip that travels); an apply that fails
    leaves no "applying" line behind."""
    import numpy as np

    import jaxik
    from jaxik.studio import StudioError

    view = quiet
    doc = view.doc
    up = doc.up.axis
    root = np.asarray(jaxik.fk(doc.skeleton, doc.motion.pose).positions)[:, 0]
    assert view.scene.follow == (
        np.ptp(np.delete(root, up, axis=1), axis=0).max() > 0.5 * doc.up.height
    )
    for f in (0, 40, 80):
        doc.set_frame(f)
        grid = np.asarray(view.scene.grid.position)
        assert grid[up] == pytest.approx(doc.up.floor, abs=1e-6)
        np.testing.assert_allclose(np.delete(grid, up), np.delete(root[f], up), atol=1e-5)
    with pytest.raises(StudioError, match="no IK targets"):
        view.apply_clip()
    assert "applying" not in doc.message


def test_a_refused_upload_keeps_none_of_its_parts(quiet):
    """An upload over the limit, refused from its declared size: its parts, as they keep
    arriving, are dropped, so the server holds no buffer of them (measured by tracemalloc
    against the bytes sent; the same measure sees parts that are kept)."""
    import asyncio
    import gc
    import tracemalloc

    view = quiet
    gui = view.server.gui
    iface = gui._websock_interface  # viser's message handlers: what a browser's upload hits
    messages = viser._messages
    button = view.open._impl.uuid  # the "Open a character" upload button
    part, parts = 256 * 2**10, 24  # 6 MB in all, six times the limit
    start = messages.FileTransferStartUpload(button, "t1", "big.bvh", "", parts, part * parts)

    def send(message):
        asyncio.run(iface._handle_incoming_message(0, message))

    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        send(start)
        for k in range(parts):
            send(messages.FileTransferPart(button, "t1", k, bytes(part)))
        gc.collect()
        held = tracemalloc.get_traced_memory()[0] - before
        kept = [bytes(part) for _ in range(parts)]  # the measure sees a kept buffer
        seen = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert "uploads are limited to 1 MB" in view.error
    assert "t1" not in gui._current_file_upload_states
    assert seen >= part * parts > 0 and len(kept) == parts
    assert held < 0.05 * part * parts, f"{held / 2**20:.2f} MB still held"
    assert part * parts > 4 * UPLOAD_LIMIT
