"""Stability scores and sharpness of a video's own pictures (stabcli.evaluate.video_stability, ``stabcli metrics``)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.evaluate.video_stability import VideoStability, frame_similarity, video_stability

from .videos import scene

W, H, N = 192, 128, 48

#: Frame k's motion: (dx px, dy px, angle deg) of the picture.
Motion = Callable[[int], tuple[float, float, float]]


def _write(path: Path, motion: Motion, n: int = N, blur: float = 0.0) -> Path:
    """A clip of the project's scene image moved by ``motion``, blurred by ``blur``.

    The turn is about the top-left pixel, so the similarity between frames is
    a pure rotation (no translation) when only the angle changes.
    """
    big = scene(W, H)
    bh, bw = big.shape[:2]
    with av.open(str(path), "w") as out:
        vs = out.add_stream("libx264", rate=25)
        vs.width, vs.height, vs.pix_fmt = W, H, "yuv420p"
        vs.options = {"crf": "16", "preset": "ultrafast"}
        for k in range(n):
            dx, dy, deg = motion(k)
            # output pixel p shows big[R p + offset + d]: the picture moves by -d and turns by -deg
            m = cv2.getRotationMatrix2D((0.0, 0.0), deg, 1.0)
            m[:, 2] += np.array([(bw - W) / 2 + dx, (bh - H) / 2 + dy])
            img = cv2.warpAffine(big, m, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            if blur:
                img = cv2.GaussianBlur(img, (0, 0), blur)
            frame = av.VideoFrame.from_ndarray(np.asarray(img, dtype=np.uint8), format="bgr24")
            for packet in vs.encode(frame):
                out.mux(packet)
        for packet in vs.encode(None):
            out.mux(packet)
    return path


def _pan(k: int) -> tuple[float, float, float]:
    """A slow sinusoidal pan: one period over the clip."""
    return 8.0 * math.sin(2 * math.pi * k / N), 4.0 * math.cos(2 * math.pi * k / N), 0.0


def _shake(seed: int, px: float = 3.0, deg: float = 0.0) -> Motion:
    rng = np.random.default_rng(seed)
    table = [(float(rng.normal(0, px)), float(rng.normal(0, px)), float(rng.normal(0, deg)) if deg else 0.0)
             for _ in range(N)]
    return lambda k: table[k]


def _sway(k: int) -> tuple[float, float, float]:
    """A slow sinusoidal roll of 3 degrees (about the corner), one period over the clip."""
    return 0.0, 0.0, 3.0 * math.sin(2 * math.pi * k / N)


@pytest.fixture(scope="module")
def clips(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("stability")
    return {"pan": _write(d / "pan.mp4", _pan), "shake": _write(d / "shake.mp4", _shake(1)),
            "sway": _write(d / "sway.mp4", _sway), "roll": _write(d / "roll.mp4", _shake(2, px=0.0, deg=1.0)),
            "blurred": _write(d / "blurred.mp4", _shake(1), blur=2.0)}


@pytest.fixture(scope="module")
def scores(clips: dict[str, Path]) -> dict[str, VideoStability]:
    return {name: video_stability(path) for name, path in clips.items()}


def test_a_random_shake_scores_lower_than_a_smooth_pan(scores: dict[str, VideoStability]) -> None:
    pan, shake = scores["pan"], scores["shake"]
    assert pan.frames == shake.frames == N
    assert pan.ss_trans > 0.8 and shake.ss_trans < pan.ss_trans - 0.3, (pan, shake)


def test_a_rotating_shake_lowers_ss_rot(scores: dict[str, VideoStability]) -> None:
    sway, roll = scores["sway"], scores["roll"]
    assert sway.ss_rot > 0.9 and roll.ss_rot < sway.ss_rot - 0.5, (sway, roll)
    # turned about the corner, the sway does not translate: its ss_trans scores only measurement noise
    assert sway.ss_trans < 0.6, sway


def test_blur_lowers_sharpness(scores: dict[str, VideoStability]) -> None:
    sharp, blurred = scores["shake"], scores["blurred"]
    assert 0 < blurred.sharpness < 0.5 * sharp.sharpness, (sharp, blurred)


def test_the_similarity_is_the_motion_between_frames() -> None:
    """A known shift and turn of a textured frame is what :func:`frame_similarity` measures."""
    big = np.asarray(cv2.cvtColor(scene(W, H), cv2.COLOR_BGR2GRAY), dtype=np.uint8)
    a = big[20: 20 + H, 30: 30 + W]
    m = cv2.getRotationMatrix2D((W / 2, H / 2), 1.5, 1.0)
    m[:, 2] += np.array([2.0, -3.0])
    b = np.asarray(cv2.warpAffine(a, m, (W, H), borderMode=cv2.BORDER_REFLECT), dtype=np.uint8)
    got = frame_similarity(a, b)
    assert got is not None
    np.testing.assert_allclose(got[:, :2], m[:, :2], atol=2e-3)
    np.testing.assert_allclose(got[:, 2], m[:, 2], atol=0.2)
    assert frame_similarity(np.full((H, W), 128, np.uint8), b) is None  # no corners: no motion


def test_metrics_shows_the_columns_for_any_video(clips: dict[str, Path], scores: dict[str, VideoStability]) -> None:
    video = clips["shake"]
    r = CliRunner().invoke(cli, ["metrics", str(video)])
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    row = [c.strip() for c in next(x for x in lines if x.startswith(f"| {video} ")).strip("|").split("|")]
    table = dict(zip(header, row, strict=True))
    want = scores["shake"]
    assert float(table["ss_trans"]) == round(want.ss_trans, 4) and float(table["ss_rot"]) == round(want.ss_rot, 4)
    assert float(table["sharpness"]) == round(want.sharpness, 2)
    assert "ss_trans, ss_rot:" in r.output and "sharpness:" in r.output  # the footnote says what they are
    r = CliRunner().invoke(cli, ["metrics", str(video), str(clips["pan"]), "--json"])
    assert r.exit_code == 0, r.output
    shake, pan = (json.loads(x) for x in r.output.splitlines())
    for key in ("ss_trans", "ss_rot", "sharpness", "itf_db", "itf_masked_db"):
        assert isinstance(shake[key], float) and math.isfinite(shake[key]), shake
    assert shake["ss_trans"] == float(table["ss_trans"]) and pan["ss_trans"] == round(scores["pan"].ss_trans, 4)
    assert "stability" not in shake  # the path's stability needs a stabcli output's corrections


def test_a_stabcli_output_keeps_its_path_stability(tiny_flight: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "-o", str(tmp_path), "-q",
                                 "--no-side-by-side"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["metrics", str(tmp_path / "flight.stabilized.mp4"), "--json"])
    assert r.exit_code == 0, r.output
    row = json.loads(r.output)
    assert 0 <= row["stability"] <= 1 and 0 <= row["ss_trans"] <= 1 and 0 <= row["ss_rot"] <= 1, row
    assert row["sharpness"] > 0 and "cropping" in row and "distortion" in row


def test_too_short_a_video_has_no_score(tmp_path: Path) -> None:
    one = video_stability(_write(tmp_path / "one.mp4", _pan, n=1))
    assert one.frames == 1 and math.isnan(one.ss_trans) and math.isnan(one.ss_rot) and one.sharpness > 0
    short = _write(tmp_path / "short.mp4", _shake(3), n=6)  # enough for ITF, too few frames for 5 low frequencies
    assert math.isnan(video_stability(short).ss_trans)
    r = CliRunner().invoke(cli, ["metrics", str(short), "--json"])
    assert r.exit_code == 0, r.output

    def no_nan(word: str) -> None:
        raise AssertionError(f"{word} in strict JSON")

    row = json.loads(r.output, parse_constant=no_nan)
    assert row["ss_trans"] is None and row["ss_rot"] is None and row["sharpness"] > 0, row
    r = CliRunner().invoke(cli, ["metrics", str(short)])
    assert r.exit_code == 0 and "| n/a | n/a |" in r.output, r.output
