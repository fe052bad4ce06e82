"""The local certificate: spectral radius of the latent closed loop at z*, and the sampled decrease ball."""

import jax
import jax.numpy as jnp
import numpy as np

from compact_jax.lyapunov.certificate import latent_closed_loop, local_certificate
from compact_jax.lyapunov.model import LyapunovConfig, init_lyapunov, lyapunov_value
from compact_jax.tdmpc.config import TDMPCConfig
from compact_jax.tdmpc.model import init_params

CFG = TDMPCConfig.tiny()
LYAP = LyapunovConfig.for_latent(CFG.model.latent_dim, hidden=(16,), features=8)
RADII = jnp.array([0.05, 0.1, 0.5, 1.0, 2.0])


def test_certificate_matches_a_direct_computation_and_vmaps():
    params = init_params(CFG.model, jax.random.key(0))
    params = jax.tree.map(lambda x: x + 0.05 * jax.random.normal(jax.random.key(1), x.shape), params)
    z_star = jax.random.normal(jax.random.key(2), (CFG.model.latent_dim,))
    v_variables = init_lyapunov(LYAP, jax.random.key(3), z_star, jnp.full(CFG.model.latent_dim, 0.5))
    key = jax.random.key(4)
    cert = local_certificate(params, v_variables, key, RADII, cfg=CFG, lyap_cfg=LYAP, num_directions=32)

    f = latent_closed_loop(params, CFG)
    rho = np.max(np.abs(np.linalg.eigvals(np.asarray(jax.jacfwd(f)(z_star)))))
    np.testing.assert_allclose(float(cert["spectral_radius"]), rho, rtol=1e-4)
    np.testing.assert_allclose(float(cert["fixed_point_offset"]),
                               float(jnp.linalg.norm((f(z_star) - z_star) / 0.5)), rtol=1e-5)
    fraction = np.asarray(cert["decrease_fraction"])
    assert fraction.shape == (5,) and np.all((fraction >= 0) & (fraction <= 1))
    holds = np.cumprod(fraction == 1.0).astype(bool)
    expected_radius = float(np.max(np.where(holds, np.asarray(RADII), 0.0)))
    assert float(cert["decrease_radius"]) == expected_radius
    # V(f(z*)) > 0 = V(z*) unless z* is a fixed point: the offset is what a ball must exceed.
    assert float(lyapunov_value(LYAP, v_variables, f(z_star))) > 0.0

    population = jax.tree.map(lambda x: jnp.stack([x, 0.5 * x]), params)
    batched = jax.vmap(lambda p: local_certificate(p, v_variables, key, RADII, cfg=CFG, lyap_cfg=LYAP,
                                                   num_directions=32))(population)
    np.testing.assert_allclose(float(batched["spectral_radius"][0]), float(cert["spectral_radius"]), rtol=1e-5)
    assert batched["decrease_fraction"].shape == (2, 5)
