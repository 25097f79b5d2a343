"""The look-ahead mode: the same filters, smoothed with the frames that follow (Rauch-Tung-Striebel).

``--lookahead SECONDS`` (0: the causal filter) runs the causal filter of
every channel over the whole video first, keeping each step's filtered and
predicted state (:class:`History`), then smooths it backwards with the
Rauch-Tung-Striebel equations of the **same** state-space model:

``x_s[k] = x_f[k] + G_k (x_s[k+1] - x_p[k+1])``, ``G_k = P_f[k] F_{k+1}' P_p[k+1]^-1``.

With a look-ahead of ``L`` frames (fixed lag) frame ``k``'s intended pose
uses frames ``0..k+L`` only: unrolled from ``x_s[k+L] = x_f[k+L]``,

``H x_s[k] = H x_f[k] + sum_{m=1..L} H G_k ... G_{k+m-1} (x_f[k+m] - x_p[k+m])``,

which :func:`smoothed_positions` evaluates for all frames at once, one lag
at a time. ``all`` (fixed interval) smooths with the whole video. The
commanded filters are smoothed like the no-input ones: their predictions
carry the pilot's commands, so the future of the log enters as well as the
future of the video. A scene cut (a restart of the filters) ends a segment:
nothing is smoothed across it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

#: ``--lookahead all``: the whole video (fixed-interval smoothing).
ALL = "all"


@dataclass
class History:
    """One channel filter's run: per frame its filtered state, and per step its transition and prediction.

    ``starts`` are the frames where a segment begins (the first frame, and each restart).
    """

    x_f: list[Array] = field(default_factory=list)
    P_f: list[Array] = field(default_factory=list)
    F: list[Array | None] = field(default_factory=list)
    x_p: list[Array | None] = field(default_factory=list)
    P_p: list[Array | None] = field(default_factory=list)
    starts: list[int] = field(default_factory=list)
    #: The measurement row: the intended pose is ``H x``.
    H: Array = field(default_factory=lambda: np.zeros((1, 0)))

    def start(self, H: Array) -> None:
        """A segment begins at the next frame (the filter was started on its measurement)."""
        self.H = np.asarray(H, dtype=np.float64).copy()
        self.starts.append(len(self.x_f))
        self._begin(None, None, None)

    def drop_pending(self) -> None:
        """Forget the current frame's prediction: the filter restarts on this frame instead (a cut)."""
        if self.x_f and self.F[-1] is not None:
            for column in (self.x_f, self.P_f, self.F, self.x_p, self.P_p):
                column.pop()

    def predicted(self, F: Array, x_p: Array, P_p: Array) -> None:
        """The next frame's prediction from the current one (its filtered state until an update)."""
        self._begin(F.copy(), x_p.reshape(-1).copy(), P_p.copy())
        self.filtered(x_p, P_p)

    def _begin(self, F: Array | None, x_p: Array | None, P_p: Array | None) -> None:
        self.F.append(F)
        self.x_p.append(x_p)
        self.P_p.append(P_p)
        self.x_f.append(np.zeros(0))
        self.P_f.append(np.zeros((0, 0)))

    def filtered(self, x: Array, P: Array, shift_prediction: float = 0.0) -> None:
        """The current frame's state after its update (and any shift): overwritten until the next frame.

        ``shift_prediction``: a known move of the position made to the prediction itself (before the
        update), added to the recorded prediction too: it is part of the step's transition, not
        information from the frame (else the smoother would carry it back to the frames before).
        """
        self.x_f[-1] = x.reshape(-1).copy()
        self.P_f[-1] = P.copy()
        x_p = self.x_p[-1]
        if shift_prediction and x_p is not None:
            x_p[0] += shift_prediction

    def __len__(self) -> int:
        return len(self.x_f)


def _segments(h: History) -> list[tuple[int, int]]:
    bounds = [*h.starts, len(h)]
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def _gains(h: History, a: int, b: int) -> tuple[Array, Array]:
    """The RTS gains ``G_k`` (k = a .. b-2) and innovations ``d_k = x_f[k] - x_p[k]`` (k = a+1 .. b-1) of a
    segment, as arrays (``d[0]`` is zero)."""
    n = h.x_f[a].shape[0]
    count = b - a
    G = np.zeros((max(count - 1, 0), n, n))
    d = np.zeros((count, n))
    for i in range(1, count):
        k = a + i
        F, P_p = h.F[k], h.P_p[k]
        x_p = h.x_p[k]
        assert F is not None and P_p is not None and x_p is not None
        # G_{k-1} = P_f[k-1] F_k' P_p[k]^+: the pseudo-inverse, since a commanded filter's held input is
        # known exactly (a zero row and column of P_p) and P_p is then singular.
        G[i - 1] = h.P_f[k - 1] @ F.T @ np.linalg.pinv(P_p, rcond=1e-12, hermitian=True)
        d[i] = h.x_f[k] - x_p
    return G, d


def smoothed_positions(h: History, H: Array, lag: int | str) -> Array:
    """``H x`` of each frame, smoothed with ``lag`` frames of look-ahead (``"all"``: the whole segment).

    Parameters
    ----------
    h : History
        The causal filter's run.
    H : array, shape (1, n) or (n,)
        The measurement row (the intended pose is ``H x``).
    lag : int or "all"
        Frames of look-ahead (0: the causal filter's own ``H x_f``).

    Returns
    -------
    array, shape (len(h),)
    """
    row = np.asarray(H, dtype=np.float64).reshape(-1)
    out = np.empty(len(h))
    for a, b in _segments(h):
        x_f = np.stack(h.x_f[a:b])
        pos = x_f @ row
        if lag == 0 or b - a < 2:
            out[a:b] = pos
            continue
        G, d = _gains(h, a, b)
        count = b - a
        if lag == ALL:
            out[a:b] = _fixed_interval(x_f, G, d) @ row
            continue
        assert isinstance(lag, int) and lag > 0
        # R_m[k] = H G_k ... G_{k+m-1}; the term of lag m is R_m[k] d[k+m] (where k + m is in the segment).
        r = np.tile(row, (count, 1))
        for m in range(1, min(lag, count - 1) + 1):
            ks = count - m  # frames k that have a frame k + m
            r[:ks] = np.einsum("kn,knm->km", r[:ks], G[m - 1: m - 1 + ks])
            pos[:ks] += np.einsum("kn,kn->k", r[:ks], d[m: m + ks])
        out[a:b] = pos
    return out


def _fixed_interval(x_f: Array, G: Array, d: Array) -> Array:
    """The RTS backward pass over a whole segment: ``x_s[k] = x_f[k] + G_k (x_s[k+1] - x_p[k+1])``."""
    x_s = x_f.copy()
    for k in range(len(x_f) - 2, -1, -1):
        # x_s[k+1] - x_p[k+1] = (x_s[k+1] - x_f[k+1]) + d[k+1]
        x_s[k] = x_f[k] + G[k] @ (x_s[k + 1] - x_f[k + 1] + d[k + 1])
    return x_s


def blended_path(histories: dict[tuple[str, str], History], weights: list[dict[str, float]],
                 channels: tuple[str, ...], lag: int | str) -> Array:
    """The intended path smoothed with ``lag`` frames of look-ahead, shape ``(n, len(channels))``.

    Per channel its no-input filter's smoothed position, and where a commanded
    filter ran, the blend ``w * model + (1 - w) * free`` with the fallback's
    weight ``w`` at the last frame the look-ahead sees (the causal run's
    weights, ``weights[k][channel]``): a model that stops fitting within the
    look-ahead is already trusted less.
    """
    n = len(weights)
    out = np.zeros((n, len(channels)))
    for i, ch in enumerate(channels):
        free_h = histories[("free", ch)]
        free = smoothed_positions(free_h, free_h.H, lag)
        model_h = histories.get(("model", ch))
        if model_h is None or not len(model_h):
            out[:, i] = free
            continue
        model = smoothed_positions(model_h, model_h.H, lag)
        # With the whole video ahead, the weight of the frame itself: a model that fails for a while
        # and recovers is dropped only there.
        ahead = np.arange(n) if lag in (0, ALL) else np.minimum(np.arange(n) + int(lag), n - 1)
        w = np.array([weights[int(j)].get(ch, 1.0) for j in ahead])
        out[:, i] = w * model + (1.0 - w) * free
    return out


def lag_frames(lookahead: float | str, fps: float) -> int | str:
    """``--lookahead`` in frames at ``fps`` (``"all"`` stays ``"all"``)."""
    if lookahead == ALL:
        return ALL
    assert isinstance(lookahead, (int, float))
    return max(0, int(round(float(lookahead) * fps)))
