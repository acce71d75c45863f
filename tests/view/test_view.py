"""``dhmlite view``: the scene, the live loop (the stream's parsing and per-frame errors),
and the page in headless Chromium (skipped where viser or Chromium is missing)."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest
import torch

pytest.importorskip("viser")

from dhmlite.model.decoder import lbs_baseline  # noqa: E402
from dhmlite.runtime.fast import FastDecoder, random_quaternions  # noqa: E402
from dhmlite.runtime.stream import StreamDecoder, decode_frames  # noqa: E402
from dhmlite.view import browser  # noqa: E402
from dhmlite.view.scene import HandScene, feed_lines, skeleton_segments  # noqa: E402
from tests.runtime.conftest import arched, keypoints_of  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """A hand_model folder (the arched 1500-vertex stand-in) and 6 frames of its keypoints."""
    from dhmlite.io import save_hand_model
    from dhmlite.runtime.fast import stand_in_hand

    hand = arched(stand_in_hand(1500, seed=1))
    folder = tmp_path_factory.mktemp("view") / "hand_model"
    save_hand_model(hand, folder)
    dec = lbs_baseline(hand).eval()
    q = random_quaternions(6, angle=0.5, generator=torch.Generator().manual_seed(3))
    kp = keypoints_of(dec, q).double().numpy()
    return folder, FastDecoder.from_decoder(dec), kp


@pytest.fixture
def scene(template):
    s = HandScene(template[1], port=free_port())
    yield s
    s.stop()


def test_skeleton_segments_are_the_rig_tree():
    b = skeleton_segments()
    assert b.shape == (20, 2)  # 21 keypoints, one root: 20 bones
    assert len(set(b[:, 0])) == 20 and set(b[:, 1]) <= set(range(21))


def test_show_poses_the_mesh(scene, template):
    _, fast, kp = template
    v = fast.from_keypoints(torch.as_tensor(kp[:1], dtype=torch.float32))[0].numpy()
    scene.show(v, kp[0])
    assert np.allclose(scene.mesh.vertices, v * 1e-3, atol=1e-6)
    assert np.allclose(scene.joints.points, kp[0] * 1e-3, atol=1e-6)
    assert scene.updates == 1


def test_feed_lines_reports_a_bad_line_and_goes_on(scene, template, capsys):
    _, fast, kp = template
    lines = [json.dumps(k.tolist()) for k in kp]
    lines.insert(3, '{"keypoints": [[0, 0]]}')
    lines.insert(5, "not json")
    shown = feed_lines(StreamDecoder(fast, "jsonl"), scene, lines)
    assert shown == 6 and scene.updates == 6
    assert [f for f, _ in scene.errors] == [3, 5]
    err = capsys.readouterr().err
    assert "frame 3: expected 21 keypoints, got 1" in err and "frame 5: not valid JSON" in err
    assert "frame 5" in scene.last_error.content
    assert np.allclose(scene.mesh.vertices,
                       fast.from_keypoints(torch.as_tensor(kp[-1:], dtype=torch.float32))[0].numpy() * 1e-3,
                       atol=1e-5)  # fmt: skip


def test_the_lbs_overlay_is_the_baseline_decode(template):
    """A trained model (correctives of a few mm): the page's LBS overlay, decoded while it
    is shown, is the template by skinning alone, and differs from the model's mesh."""
    from tests.runtime.conftest import make_decoder

    _, base_fast, kp = template
    dec = make_decoder(base_fast.hand())
    fast, baseline = FastDecoder.from_decoder(dec), FastDecoder.from_decoder(lbs_baseline(dec))
    scene = HandScene(fast, port=free_port(), baseline=baseline)
    try:
        lines = [json.dumps(k.tolist()) for k in kp[:3]]
        feed_lines(StreamDecoder(fast, "jsonl"), scene, lines)
        assert not scene.lbs_mesh.visible  # off by default, not decoded
        scene.show_lbs.value = True
        assert scene.lbs_mesh.visible
        assert feed_lines(StreamDecoder(fast, "jsonl"), scene, lines) == 3
        want = baseline.from_keypoints(torch.as_tensor(kp[2:3], dtype=torch.float32))[0].numpy()
        assert np.abs(scene.lbs_mesh.vertices - want * 1e-3).max() < 1e-5
        gap = np.linalg.norm(scene.lbs_mesh.vertices - scene.mesh.vertices, axis=1).max() * 1e3
        assert gap > 0.5, gap  # mm: the correctives
    finally:
        scene.stop()


def test_live_real_capture(scene, template, capsys):
    """30 frames of a real capture on the stream, a bad line in the middle: 30 updates."""
    from dhmlite.io.realdata import load_real_keypoints, real_data_dir

    real = real_data_dir()
    files = sorted((real / "keypoints").glob("*.npz")) if real else []
    if not files:
        pytest.skip("no real captures (../shared/data/real/keypoints)")
    kp = load_real_keypoints(files[0]).keypoints[:30]
    assert len(kp) == 30
    _, fast, _ = template
    lines = [json.dumps({"keypoints": k.tolist(), "units": "mm", "id": i}) for i, k in enumerate(kp)]
    lines.insert(15, json.dumps({"keypoints": [[float("nan")] * 3] * 21}).replace("NaN", "null"))
    stream = StreamDecoder(fast, "jsonl")
    shown = feed_lines(stream, scene, lines)
    err = capsys.readouterr().err
    assert shown == 30 and scene.updates == 30, err
    assert [f for f, _ in scene.errors] == [15]
    assert "frame 15:" in err


chromium = pytest.mark.skipif(browser.find_chromium() is None, reason="no Chromium (apt-get install chromium)")


@chromium
def test_page_shows_the_hand_and_steps(template):
    """The viewer on a keypoint file's frames, opened in headless Chromium: the hand covers
    a plausible share of the render, and stepping a frame changes the pixels."""
    _, fast, kp = template
    verts = decode_frames(fast, kp, np.ones(kp.shape[:2], bool))
    scene = HandScene(fast, port=free_port())
    try:
        slider = scene.add_player(verts, kp, [f"f{i}" for i in range(len(kp))])
        url = f"http://127.0.0.1:{scene.server.get_port()}/"
        with browser.HeadlessBrowser(url, (640, 480)):
            client = browser.wait_for_client(scene.server, 60)
            camera = scene.camera_pose()  # fixed: the same view of both frames
            first = browser.render(client, (320, 240), camera)
            share = browser.covered_share(first)
            assert 0.02 < share < 0.8, share
            slider.value = 4
            second = browser.render(client, (320, 240), camera)
            changed = float((np.abs(first.astype(int) - second.astype(int)).sum(-1) > 30).mean())
            assert changed > 0.005, changed
            assert 0.02 < browser.covered_share(second) < 0.8
            sent = {}  # the page's screenshot button: a PNG download to that browser
            client.send_file_download = lambda name, data, **kw: sent.update(name=name, data=data)
            scene._send_screenshot(client)
            assert sent["name"].endswith(".png") and sent["data"][:8] == b"\x89PNG\r\n\x1a\n"
    finally:
        scene.stop()


def test_command_refuses_a_frame_beyond_the_file(template, tmp_path, capsys):
    from dhmlite.cli import main

    folder, _, kp = template
    np.save(tmp_path / "kp.npy", kp)
    rc = main(["view", str(folder), "--keypoints", str(tmp_path / "kp.npy"), "--screenshot",
               str(tmp_path / "x.png"), "--frame", "6"])  # fmt: skip
    assert rc == 2 and "--frame: expected a frame in 0..5, got 6" in capsys.readouterr().err


@chromium
def test_command_screenshot(template, tmp_path):
    """``dhmlite view PATH --keypoints FILE --screenshot OUT.png --frame N`` writes the
    render of frame N: the hand on it, and another frame's differs."""
    import matplotlib.image

    from dhmlite.cli import main

    folder, _, kp = template
    np.save(tmp_path / "kp.npy", kp)
    images = []
    for frame in (0, 4):
        out = tmp_path / f"f{frame}.png"
        rc = main(["view", str(folder), "--keypoints", str(tmp_path / "kp.npy"), "--port", str(free_port()),
                   "--screenshot", str(out), "--frame", str(frame), "--size", "320", "240"])  # fmt: skip
        assert rc == 0 and out.exists()
        img = (matplotlib.image.imread(out)[..., :3] * 255).astype(np.uint8)
        assert img.shape == (240, 320, 3)
        assert 0.02 < browser.covered_share(img) < 0.8
        images.append(img.astype(int))
    assert (np.abs(images[0] - images[1]).sum(-1) > 30).mean() > 0.005
