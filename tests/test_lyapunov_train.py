"""Training V: a known stable linear system gets a V with no violations; validation, calibration, determinism."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from compact_jax.lyapunov.metrics import StabilityCriteria, stability_metrics
from compact_jax.lyapunov.model import LyapunovConfig, lyapunov_value
from compact_jax.lyapunov.train import LyapunovData, LyapunovTrainConfig, cost_to_go, fit_lyapunov

# Non-normal, spectral radius 0.9: x_{t+1} = A x_t converges, yet ‖x‖ grows on some steps (‖A‖₂ ≈ 1.14).
A = np.array([[0.9, 0.6], [0.0, 0.85]], np.float32)
T = 60
CFG = LyapunovConfig.for_latent(2, hidden=(32, 32), features=16)
CRIT = StabilityCriteria(tol=0.01)  # stricter than the default: a linear system's V has no pixel noise


def _trajectories(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, 2 * np.pi, n)
    x = np.stack([np.cos(angle), np.sin(angle)], axis=-1).astype(np.float32) * rng.uniform(0.5, 1.5, (n, 1))
    xs = [x]
    for _ in range(T):
        xs.append(xs[-1] @ A.T)
    return np.stack(xs, axis=1)  # (n, T+1, 2)


def _data(z: np.ndarray) -> LyapunovData:
    n = z.shape[0]
    cost = cost_to_go(jnp.sum(jnp.asarray(z) ** 2, axis=-1))  # Σ_{k≥t} ‖x_k‖²: a quadratic Lyapunov function
    return LyapunovData(
        z=jnp.asarray(z),
        decrease=jnp.ones((n, T), bool),
        target=cost / jnp.median(cost[:, 0]),
        lower=jnp.zeros((n, T + 1)),
    )


@pytest.fixture(scope="module")
def trained():
    assert max(abs(np.linalg.eigvals(A))) < 1 < np.linalg.norm(A, 2)
    # No input noise: that smoothness prior is for pixel latents; these states are exact.
    tcfg = LyapunovTrainConfig(steps=1500, batch_episodes=32, chunk=250, input_noise=0.0)
    data = _data(_trajectories(0, 128))
    return (*fit_lyapunov(data, jnp.zeros(2), jax.random.key(0), CFG, tcfg, CRIT, progress=False), data)


def test_stable_linear_system_has_no_violations_on_fresh_trajectories(trained):
    variables, log, _ = trained
    assert log[-1]["loss"] < log[0]["loss"]
    fresh = _trajectories(1, 64)
    v = lyapunov_value(CFG, variables, jnp.asarray(fresh))
    agg = jax.tree.map(np.asarray, stability_metrics(v, criteria=CRIT)["aggregate"])
    assert int(agg["violations"]) == 0
    assert bool(agg["all_stable"])
    # The test has teeth: the squared norm, not a Lyapunov function of this system, does violate.
    norm2 = jnp.sum(jnp.asarray(fresh) ** 2, axis=-1)
    assert int(stability_metrics(norm2, criteria=CRIT)["aggregate"]["violations"]) > 0


def test_calibration_and_equilibrium(trained):
    variables, _, data = trained
    np.testing.assert_allclose(float(jnp.median(lyapunov_value(CFG, variables, data.z[:, 0]))), 1.0, rtol=1e-3)
    assert float(lyapunov_value(CFG, variables, jnp.zeros(2))) == 0.0


def test_training_is_deterministic_and_validates_its_data():
    data = _data(_trajectories(2, 8))
    tcfg = LyapunovTrainConfig(steps=30, batch_episodes=4, chunk=20)  # a full chunk and a remainder
    a, log = fit_lyapunov(data, jnp.zeros(2), jax.random.key(3), CFG, tcfg, progress=False)
    b, _ = fit_lyapunov(data, jnp.zeros(2), jax.random.key(3), CFG, tcfg, progress=False)
    assert [row["step"] for row in log] == [20, 30]
    assert jax.tree.all(jax.tree.map(lambda x, y: bool(jnp.array_equal(x, y)), a, b))
    with pytest.raises(ValueError, match="no step marked for decrease"):
        fit_lyapunov(data.replace(decrease=jnp.zeros_like(data.decrease)), jnp.zeros(2), jax.random.key(0), CFG,
                     tcfg, progress=False)
    with pytest.raises(ValueError, match="target must have shape"):
        fit_lyapunov(data.replace(target=data.target[:, :-1]), jnp.zeros(2), jax.random.key(0), CFG, tcfg,
                     progress=False)
    with pytest.raises(ValueError, match="z_star"):
        fit_lyapunov(data, jnp.zeros(3), jax.random.key(0), CFG, tcfg, progress=False)
    with pytest.raises(ValueError, match="alpha"):
        LyapunovTrainConfig(alpha=1.0)
