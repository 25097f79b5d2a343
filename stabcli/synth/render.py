"""The frames of a synthetic flight, and its video ``flight.mp4``.

:func:`render_frames` draws a planar scene (the shipped photo, tiled without
end by ``BORDER_WRAP``) seen through each frame's true pose, optional moving
textured patches, and Gaussian sensor noise. :func:`write_video` encodes the
frames with :class:`stabcli.io.videowriter.VideoWriter` (H.264, yuv420p, BT.601
limited range) into a temporary file for the caller to commit.

Moving objects and sensor noise have their own random streams
(:func:`stabcli.synth.config.random_streams`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from importlib import resources
from pathlib import Path
from statistics import NormalDist

import av
import cv2
import numpy as np
from av.video.reformatter import Interpolation
from numpy.typing import NDArray

from stabcli.errors import ConfigError, InputError
from stabcli.geometry import Similarity, image_centre, invert_similarity, similarity_matrix
from stabcli.io.frames import RANGE_LIMITED, ColorTags, frame_planes
from stabcli.io.videowriter import VideoWriter
from stabcli.synth.config import SynthConfig, random_streams
from stabcli.synth.simulate import FlightTruth
from stabcli.types import FloatArray, Planes

Matrix = NDArray[np.float64]  # shape (3, 3)

#: Frame 0 shows a central crop of the scene this much narrower than the scene.
SCENE_MARGIN = 1.25
#: Moving objects: per-object area as a fraction of the frame, and the total cap.
OBJECT_AREA_RANGE = (0.08, 0.15)
OBJECT_TOTAL_AREA = 0.18


def load_scene_photo() -> NDArray[np.uint8]:
    """The shipped scene photo ``stabcli/data/scene.jpg``, BGR, shape (480, 848, 3)."""
    data = resources.files("stabcli").joinpath("data/scene.jpg").read_bytes()
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError("stabcli/data/scene.jpg cannot be decoded (broken installation)")
    return np.asarray(img, dtype=np.uint8)


def scene_for(cfg: SynthConfig) -> tuple[NDArray[np.uint8], Matrix]:
    """The scene image for ``cfg`` and the base placement of frame 0.

    The photo is resized so that frame 0 is a central crop of it, the photo
    being ``SCENE_MARGIN`` (1.25) times wider (or taller, whichever binds)
    than the frame.

    Returns
    -------
    scene : array, shape (Hs, Ws, 3), uint8
    base : array, shape (3, 3)
        Maps frame-0 pixels to scene pixels (a translation, centres aligned).
    """
    photo = load_scene_photo()
    ph, pw = photo.shape[:2]
    factor = SCENE_MARGIN * max(cfg.width / pw, cfg.height / ph)
    size = (max(2, round(pw * factor)), max(2, round(ph * factor)))
    interp = cv2.INTER_AREA if factor < 1.0 else cv2.INTER_CUBIC
    scene = np.asarray(cv2.resize(photo, size, interpolation=interp), dtype=np.uint8)
    sc = image_centre(size[0], size[1])
    oc = image_centre(cfg.width, cfg.height)
    base = np.eye(3)
    base[0, 2] = sc[0] - oc[0]
    base[1, 2] = sc[1] - oc[1]
    return scene, base


@dataclass(frozen=True)
class _MovingObject:
    patch: NDArray[np.uint8]
    position: Callable[[float], tuple[float, float]]  # centre in scene pixels at time t


def _triangle(u: float, length: float) -> float:
    """Bounce ``u`` into ``[0, length]``."""
    if length <= 0.0:
        return 0.0
    r = u % (2.0 * length)
    return length - abs(r - length)


def _make_objects(
    cfg: SynthConfig, truth: FlightTruth, scene: NDArray[np.uint8], rng: np.random.Generator
) -> list[_MovingObject]:
    """Moving patches: crops of the scene, turned over and framed in a
    saturated colour; even ones bounce on straight lines, odd ones circle.
    They move inside the box swept by the camera footprint."""
    n = cfg.moving_objects
    if n == 0:
        return []
    frame_area = float(cfg.width * cfg.height)
    areas = rng.uniform(OBJECT_AREA_RANGE[0], OBJECT_AREA_RANGE[1], n)
    if areas.sum() > OBJECT_TOTAL_AREA:
        areas *= OBJECT_TOTAL_AREA / areas.sum()
    # Footprint box of the flight in scene pixels.
    centres = np.array(image_centre(scene.shape[1], scene.shape[0])) + truth.true[:, 2:4]
    half = 0.5 * np.array([cfg.width, cfg.height])[None, :] * np.exp(truth.true[:, 1:2])
    box_lo = (centres - half).min(axis=0)
    box_hi = (centres + half).max(axis=0)
    objects: list[_MovingObject] = []
    for i in range(n):
        aspect = float(rng.uniform(0.7, 1.4))
        w = int(np.clip(round(math.sqrt(areas[i] * frame_area * aspect)), 4, cfg.width // 2))
        h = int(np.clip(round(math.sqrt(areas[i] * frame_area / aspect)), 4, cfg.height // 2))
        x0 = int(rng.integers(0, scene.shape[1] - w + 1))
        y0 = int(rng.integers(0, scene.shape[0] - h + 1))
        patch = np.ascontiguousarray(scene[y0 : y0 + h, x0 : x0 + w][::-1, ::-1])
        hue = int(rng.integers(0, 180))
        colour = cv2.cvtColor(np.array([[[hue, 255, 255]]], dtype=np.uint8), cv2.COLOR_HSV2BGR)[0, 0]
        border = max(1, round(0.08 * min(w, h)))
        patch[:border, :] = colour
        patch[-border:, :] = colour
        patch[:, :border] = colour
        patch[:, -border:] = colour
        lo = box_lo + 0.5 * np.array([w, h])
        hi = np.maximum(box_hi - 0.5 * np.array([w, h]), lo)
        start = lo + rng.uniform(0.0, 1.0, 2) * (hi - lo)
        if i % 2 == 0:
            speed = float(rng.uniform(0.1, 0.35)) * cfg.width
            heading = float(rng.uniform(0.0, 2.0 * np.pi))
            vel = speed * np.array([math.cos(heading), math.sin(heading)])
            objects.append(_MovingObject(patch, _bounce_path(lo, hi, start, vel)))
        else:
            radius = float(rng.uniform(0.05, 0.15)) * cfg.width
            omega = float(rng.choice([-1.0, 1.0])) * 2.0 * np.pi / float(rng.uniform(3.0, 8.0))
            phase = float(rng.uniform(0.0, 2.0 * np.pi))
            objects.append(_MovingObject(patch, _circle_path(start, radius, omega, phase)))
    return objects


def _bounce_path(
    lo: FloatArray, hi: FloatArray, start: FloatArray, vel: FloatArray
) -> Callable[[float], tuple[float, float]]:
    lo_x, lo_y = float(lo[0]), float(lo[1])
    len_x, len_y = float(hi[0] - lo[0]), float(hi[1] - lo[1])
    s_x, s_y = float(start[0] - lo[0]), float(start[1] - lo[1])
    v_x, v_y = float(vel[0]), float(vel[1])

    def position(t: float) -> tuple[float, float]:
        return lo_x + _triangle(s_x + v_x * t, len_x), lo_y + _triangle(s_y + v_y * t, len_y)

    return position


def _circle_path(
    centre: FloatArray, radius: float, omega: float, phase: float
) -> Callable[[float], tuple[float, float]]:
    cx, cy = float(centre[0]), float(centre[1])

    def position(t: float) -> tuple[float, float]:
        return cx + radius * math.cos(omega * t + phase), cy + radius * math.sin(omega * t + phase)

    return position


def _paste(frame: NDArray[np.uint8], patch: NDArray[np.uint8], cx: float, cy: float) -> None:
    """Draw ``patch`` centred at ``(cx, cy)`` (nearest pixel), clipped."""
    h, w = patch.shape[:2]
    x0 = math.floor(cx - (w - 1) / 2.0 + 0.5)
    y0 = math.floor(cy - (h - 1) / 2.0 + 0.5)
    fx0, fy0 = max(x0, 0), max(y0, 0)
    fx1, fy1 = min(x0 + w, frame.shape[1]), min(y0 + h, frame.shape[0])
    if fx1 <= fx0 or fy1 <= fy0:
        return
    frame[fy0:fy1, fx0:fx1] = patch[fy0 - y0 : fy1 - y0, fx0 - x0 : fx1 - x0]


def _noise_table(std: float) -> NDArray[np.float32]:
    """256 Gaussian quantiles (unit variance after normalisation) times
    ``std``: a random byte through this table is a Gaussian sample, truncated
    at +-2.9 std and quantised to 1/256 of probability (ample for 8-bit
    pixels, and several times faster than drawing normals)."""
    nd = NormalDist()
    q = np.array([nd.inv_cdf((i + 0.5) / 256.0) for i in range(256)])
    q /= math.sqrt(float(np.mean(q**2)))
    return np.asarray(q * std, dtype=np.float32).reshape(256, 1)


def render_frames(cfg: SynthConfig, truth: FlightTruth) -> Iterator[NDArray[np.uint8]]:
    """Render the frames of a flight, one at a time.

    Frame ``k`` shows the scene through ``base @ M_k`` (``M_k`` the similarity
    matrix of ``truth.true[k]`` about the frame centre, ``base`` the frame-0
    placement of :func:`scene_for`): one ``cv2.warpAffine`` with bilinear
    interpolation and ``BORDER_WRAP``, so the scene never ends and the picture
    always moves the way the camera does (a mirrored scene would reverse the
    apparent motion past its edge and corrupt the ground truth). Moving
    objects are drawn at ``(base M_k)^{-1}`` of their scene positions, then
    Gaussian noise of ``cfg.noise`` grey levels is added per pixel and
    channel. Memory use does not depend on the flight length.

    Parameters
    ----------
    cfg : SynthConfig
    truth : FlightTruth
        From :func:`stabcli.synth.simulate.simulate_flight` with the same ``cfg``.

    Yields
    ------
    array, shape (height, width, 3), uint8
        BGR frames.
    """
    n = cfg.n_frames
    if truth.true.shape != (n, 4) or truth.time_s.shape != (n,):
        raise ConfigError(
            f"synthetic flight: truth has {truth.true.shape[0]} frames but the config gives {n}; "
            "render with the config the truth was simulated from"
        )
    _, _, rng_objects, rng_noise = random_streams(cfg.seed)
    scene, base = scene_for(cfg)
    objects = _make_objects(cfg, truth, scene, rng_objects)
    table = _noise_table(cfg.noise) if cfg.noise > 0 else None
    centre = image_centre(cfg.width, cfg.height)
    size = (cfg.width, cfg.height)
    n_bytes = cfg.width * cfg.height * 3
    sky = _sky(cfg.width, cfg.height) if cfg.textureless is not None else None
    for k in range(n):
        pose = base @ similarity_matrix(Similarity.from_array(truth.true[k]), centre)
        if cfg.readout > 0:
            frame = _rolling(scene, base, _row_poses(truth.true, k, cfg.readout, cfg.height), centre, size)
        else:
            frame = np.asarray(
                cv2.warpAffine(
                    scene,
                    pose[:2],
                    size,
                    flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                    borderMode=cv2.BORDER_WRAP,
                ),
                dtype=np.uint8,
            )
        if objects:
            to_frame = invert_similarity(pose)
            t = float(truth.time_s[k])
            for obj in objects:
                sx, sy = obj.position(t)
                fx = to_frame[0, 0] * sx + to_frame[0, 1] * sy + to_frame[0, 2]
                fy = to_frame[1, 0] * sx + to_frame[1, 1] * sy + to_frame[1, 2]
                _paste(frame, obj.patch, float(fx), float(fy))
        if table is not None:
            raw = np.frombuffer(rng_noise.bytes(n_bytes), dtype=np.uint8).reshape(cfg.height, cfg.width, 3)
            noise = cv2.LUT(raw, table)
            frame = np.asarray(cv2.add(frame, noise, dtype=cv2.CV_8U), dtype=np.uint8)
        if sky is not None and cfg.textureless is not None:
            start, length = cfg.textureless
            if start <= float(truth.time_s[k]) < start + length:
                # The noise was drawn all the same: the frames after the stretch are those without it.
                frame = sky.copy()
        yield frame


def _row_poses(true: NDArray[np.float64], k: int, readout: float, height: int) -> NDArray[np.float64]:
    """Each row's pose ``[angle, log_scale, tx, ty]`` for a rolling shutter: row ``y`` is read at
    ``u = (y / (H - 1) - 1/2) * readout`` frame intervals from the frame's instant (the middle row at
    it, so the frame's truth is its middle row's), on the parabola through the poses of frames
    ``k - 1``, ``k`` and ``k + 1`` (a smooth path: its speed at the frame is the central difference)."""
    n = true.shape[0]
    u = (np.arange(height, dtype=np.float64) / max(1, height - 1) - 0.5) * readout
    here = true[k]
    before = true[k - 1] if k > 0 else 2 * here - true[min(k + 1, n - 1)]
    after = true[k + 1] if k + 1 < n else 2 * here - before
    speed = 0.5 * (after - before)
    bend = after - 2 * here + before
    return np.asarray(here[None, :] + u[:, None] * speed[None, :] + 0.5 * (u * u)[:, None] * bend[None, :],
                      dtype=np.float64)


def _rolling(scene: NDArray[np.uint8], base: Matrix, rows: NDArray[np.float64], centre: tuple[float, float],
             size: tuple[int, int]) -> NDArray[np.uint8]:
    """The frame of a rolling shutter: row ``y`` shows the scene through ``base @ M(rows[y])``."""
    w, h = size
    cx, cy = centre
    s = np.exp(rows[:, 1])
    c, sn = s * np.cos(rows[:, 0]), s * np.sin(rows[:, 0])
    ox = cx + rows[:, 2] - (c * cx - sn * cy)
    oy = cy + rows[:, 3] - (sn * cx + c * cy)
    # The row's similarity, then the frame-0 placement: scene = base @ [[c, -sn, ox], [sn, c, oy]] @ p.
    m = np.zeros((h, 3, 3))
    m[:, 0, 0], m[:, 0, 1], m[:, 0, 2] = c, -sn, ox
    m[:, 1, 0], m[:, 1, 1], m[:, 1, 2] = sn, c, oy
    m[:, 2, 2] = 1.0
    a = np.einsum("ij,yjk->yik", np.asarray(base, dtype=np.float64), m)
    xs = np.arange(w, dtype=np.float64)[None, :]
    ys = np.arange(h, dtype=np.float64)[:, None]
    map_x = (a[:, 0, 0, None] * xs + a[:, 0, 1, None] * ys + a[:, 0, 2, None]).astype(np.float32)
    map_y = (a[:, 1, 0, None] * xs + a[:, 1, 1, None] * ys + a[:, 1, 2, None]).astype(np.float32)
    return np.asarray(cv2.remap(scene, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP), dtype=np.uint8)


def _sky(width: int, height: int) -> NDArray[np.uint8]:
    """A clear sky: a faint vertical gradient of blue-grey, no texture."""
    ramp = np.linspace(0.0, 1.0, height, dtype=np.float32)[:, None, None]
    top, bottom = np.array([200.0, 170.0, 140.0], np.float32), np.array([206.0, 178.0, 150.0], np.float32)
    return np.ascontiguousarray(np.broadcast_to(top + (bottom - top) * ramp, (height, width, 3)).round()
                                .astype(np.uint8))



#: swscale flags for BGR -> yuv420p: the default (inexact rounding) darkens
#: by about 1.5 grey levels and tints; accurate rounding is unbiased.
_ACCURATE_SWS = int(Interpolation.BILINEAR | Interpolation.ACCURATE_RND)


def _yuv420p_planes(img: NDArray[np.uint8]) -> Planes:
    """yuv420p planes (BT.601, limited range) of a BGR frame, with accurate rounding."""
    frame = av.VideoFrame.from_ndarray(img, format="bgr24").reformat(format="yuv420p", interpolation=_ACCURATE_SWS)
    return frame_planes(frame, img.shape[1], img.shape[0])


def write_video(path: Path, cfg: SynthConfig, frames: Iterable[NDArray[np.uint8]]) -> VideoWriter:
    """Encode ``frames`` (BGR, (height, width, 3) uint8) as ``path``'s video.

    H.264 (libx264, ``crf = cfg.crf``, preset veryfast), yuv420p tagged BT.601
    limited range (what the conversion produces), frame ``k`` at pts ``k`` in
    time base ``1 / fps``. The file is written under the writer's temporary
    name; on an error it is removed and the error raised.

    Returns
    -------
    VideoWriter
        Finished: the caller ``commit()``s it (renames it to ``path``) or
        ``abort()``s it (removes it).
    """
    rate = cfg.frame_rate
    time_base = Fraction(rate.denominator, rate.numerator)
    # Limited range, SMPTE 170M (BT.601) matrix, primaries and transfer.
    color = ColorTags(range=RANGE_LIMITED, space=6, primaries=6, trc=6)
    writer = VideoWriter(path, cfg.width, cfg.height, time_base, rate, codec="libx264", crf=cfg.crf, preset="veryfast",
                         color=color)
    with writer:
        for k, img in enumerate(frames):
            writer.write(_yuv420p_planes(img), k)
        writer.finish()
    return writer
