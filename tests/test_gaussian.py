"""The streaming Kalman equations equal filterpy's, the stacked ones the single-state ones, and the stabilize
path imports no heavy module."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from stabcli.intention.gaussian import (
    LinearKalman,
    predict,
    predict_stacked,
    update,
    update_stacked,
    white_acceleration_noise,
)


def _random_model(rng: np.random.Generator, n: int, m: int) -> tuple[np.ndarray, ...]:
    F = 0.95 * np.eye(n) + rng.normal(0, 0.05, (n, n))  # stable: rounding does not grow
    B = rng.normal(0, 1, (n, m))
    H = np.zeros((1, n))
    H[0, : min(2, n)] = 1.0
    a = rng.normal(0, 0.3, (n, n))
    Q = a @ a.T + 1e-3 * np.eye(n)
    R = np.array([[rng.uniform(0.1, 2.0)]])
    return F, B, H, Q, R


@pytest.mark.parametrize("n,m", [(1, 0), (2, 0), (4, 1), (6, 2)])
def test_same_numbers_as_filterpy(n: int, m: int) -> None:
    from filterpy.common import Q_continuous_white_noise
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(n * 10 + m)
    F, B, H, Q, R = _random_model(rng, n, m)
    ref = KalmanFilter(dim_x=n, dim_z=1, dim_u=max(m, 1))
    ours = LinearKalman(dim_x=n)
    for f in (ref, ours):
        f.F, f.H, f.Q, f.R = F, H, Q, R
        f.B = B if m else None
        f.x = np.arange(n, dtype=float).reshape(-1, 1)
        f.P = np.eye(n) * 2.0
    x1, P1 = ours.x[:, 0].copy(), ours.P.copy()
    for k in range(200):
        u = rng.normal(0, 1, (m, 1))
        q_step = Q * (1.0 + (k % 3))
        if m:
            ref.predict(u=u, Q=q_step)
            ours.predict(u=u, Q=q_step)
            x1, P1 = predict(x1, P1, F, q_step, u=u[:, 0], B=B)
        else:
            ref.predict(Q=q_step)
            ours.predict(Q=q_step)
            x1, P1 = predict(x1, P1, F, q_step)
        if k % 7 != 3:  # some frames without a measurement
            z = float(rng.normal(0, 3))
            ref.update(np.array([[z]]))
            ours.update(z)
            x1, P1 = update(x1, P1, z, R, H)
        np.testing.assert_allclose(ours.x, ref.x, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(ours.P, ref.P, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(x1, ref.x[:, 0], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(P1, ref.P, rtol=1e-10, atol=1e-10)
    for dt in (1 / 60, 1 / 30, 0.1, 1.0):
        np.testing.assert_allclose(white_acceleration_noise(dt, 2.5),
                                   Q_continuous_white_noise(dim=2, dt=dt, spectral_density=2.5), rtol=1e-12)


@pytest.mark.parametrize("n,m", [(1, 0), (2, 0), (4, 1), (6, 2)])
def test_the_stacked_steps_are_the_single_state_ones(n: int, m: int) -> None:
    """predict_stacked / update_stacked on g states that share F, B and H but not Q and R: each row
    is what predict / update give that state alone, with the innovation and its predicted variance."""
    rng = np.random.default_rng(100 + n * 10 + m)
    F, B, H, Q, _ = _random_model(rng, n, m)
    g = 5
    Qs = np.stack([Q * (0.5 + i) for i in range(g)])
    R = rng.uniform(0.1, 2.0, g)
    x = rng.normal(0, 1, (g, n))
    a = rng.normal(0, 0.5, (g, n, n))
    P = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(n)
    singles = [(x[i].copy(), P[i].copy()) for i in range(g)]
    for k in range(100):
        u = rng.normal(0, 1, m)
        shared_q = k % 4 == 0  # one Q for all, as the replay uses while no input lies before the first frame
        x, P = predict_stacked(x, P, F, Q if shared_q else Qs, u=u if m else None, B=B if m else None)
        singles = [predict(xi, Pi, F, Q if shared_q else Qs[i], u=u if m else None, B=B if m else None)
                   for i, (xi, Pi) in enumerate(singles)]
        if k % 7 != 3:  # some frames without a measurement
            z = float(rng.normal(0, 3))
            ys = [z - float(H[0] @ xi) for xi, _ in singles]
            ss = [float(H[0] @ Pi @ H[0] + R[i]) for i, (_, Pi) in enumerate(singles)]
            x, P, y, S = update_stacked(x, P, z, R, H)
            singles = [update(xi, Pi, z, R[i : i + 1, None], H) for i, (xi, Pi) in enumerate(singles)]
            np.testing.assert_allclose(y, ys, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(S, ss, rtol=1e-12, atol=0)
        np.testing.assert_allclose(x, [xi for xi, _ in singles], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(P, [Pi for _, Pi in singles], rtol=1e-12, atol=1e-12)


def test_the_stabilize_path_imports_no_heavy_module() -> None:
    """filterpy (scipy.stats through its package), scipy and matplotlib stay out of start-up:
    the CLI and a streaming stabilizer with a model are built without them."""
    code = (
        "import sys\n"
        "import stabcli.cli, stabcli.jobs.batch\n"
        "from stabcli.config import StabilizerConfig\n"
        "from stabcli.stabilizer import CausalStabilizer\n"
        "from stabcli.io.models import default_model\n"
        "import numpy as np\n"
        "st = CausalStabilizer(StabilizerConfig(), 64, 48, 1 / 30, default_model())\n"
        "g = np.zeros((48, 64), np.uint8)\n"
        "st.step(g, 0, np.zeros(4)); st.step(g, 33333, np.zeros(4))\n"
        "print(' '.join(m for m in ('filterpy', 'scipy', 'matplotlib', 'mcap', 'rosbags', 'pyulog')"
        " if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
