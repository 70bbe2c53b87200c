"""Posterior maths (eq. 11), KL (eq. 12) and the tanh-Gaussian policy log-prob.

The reference values are computed independently in float64 numpy (log-density fitting,
closed forms, Monte Carlo, numerical change of variables), not with the code under test.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from faultquad.agents.pearl import networks as nets


def _np_log_normal(x, mu, var):
    return -0.5 * (x - mu) ** 2 / var - 0.5 * np.log(2 * np.pi * var)


def _fit_product_by_log_density(mu, var):
    """Product of 1-D Gaussian densities per latent dim: the log of the product is a quadratic
    a x^2 + b x + c; fit it from three evaluations and read off var = -1/(2a), mu = -b/(2a)."""
    n, l = mu.shape
    out_mu, out_var = np.zeros(l), np.zeros(l)
    xs = np.array([-1.0, 0.0, 1.0])
    for j in range(l):
        logp = np.array([np.sum(_np_log_normal(x, mu[:, j], var[:, j])) for x in xs])
        a, b, _ = np.polyfit(xs, logp, 2)
        out_var[j] = -1.0 / (2 * a)
        out_mu[j] = -b / (2 * a)
    return out_mu, out_var


def test_product_of_gaussians_matches_density_product():
    rng = np.random.default_rng(0)
    mu = rng.normal(size=(7, 3))
    var = rng.uniform(0.2, 3.0, size=(7, 3))
    got_mu, got_var = nets.product_of_gaussians(jnp.asarray(mu), jnp.asarray(var))
    ref_mu, ref_var = _fit_product_by_log_density(mu, var)
    np.testing.assert_allclose(np.asarray(got_var), ref_var, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(got_mu), ref_mu, rtol=1e-4, atol=1e-5)
    # the product is narrower than every factor
    assert np.all(np.asarray(got_var) < var.min(axis=0))


def test_product_of_gaussians_batched_and_permutation_invariant():
    rng = np.random.default_rng(1)
    mu = rng.normal(size=(4, 9, 2))
    var = rng.uniform(0.1, 2.0, size=(4, 9, 2))
    got_mu, got_var = nets.product_of_gaussians(jnp.asarray(mu), jnp.asarray(var))
    assert got_mu.shape == (4, 2) and got_var.shape == (4, 2)
    perm = rng.permutation(9)
    p_mu, p_var = nets.product_of_gaussians(jnp.asarray(mu[:, perm]), jnp.asarray(var[:, perm]))
    np.testing.assert_allclose(p_mu, got_mu, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(p_var, got_var, rtol=1e-5)
    for t in range(4):
        ref_mu, ref_var = _fit_product_by_log_density(mu[t], var[t])
        np.testing.assert_allclose(np.asarray(got_mu[t]), ref_mu, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(got_var[t]), ref_var, rtol=1e-4)


def test_single_transition_posterior_is_that_gaussian():
    mu = jnp.array([[0.3, -1.2, 2.0]])
    var = jnp.array([[0.5, 1.7, 0.01]])
    p_mu, p_var = nets.product_of_gaussians(mu, var)
    np.testing.assert_allclose(p_mu, mu[0], rtol=1e-6)
    np.testing.assert_allclose(p_var, var[0], rtol=1e-6)


def test_masked_transitions_are_ignored():
    rng = np.random.default_rng(2)
    mu = rng.normal(size=(2, 6, 3)).astype(np.float32)
    var = rng.uniform(0.1, 2.0, size=(2, 6, 3)).astype(np.float32)
    mask = np.array([[1, 0, 1, 1, 0, 0], [0, 0, 0, 1, 0, 0]], bool)
    m_mu, m_var = nets.product_of_gaussians(jnp.asarray(mu), jnp.asarray(var), jnp.asarray(mask))
    for t in range(2):
        ref_mu, ref_var = _fit_product_by_log_density(
            mu[t][mask[t]].astype(np.float64), var[t][mask[t]].astype(np.float64)
        )
        np.testing.assert_allclose(np.asarray(m_mu[t]), ref_mu, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(m_var[t]), ref_var, rtol=1e-4)
    # masked entries really are ignored: changing them changes nothing
    mu2 = np.where(mask[..., None], mu, 100.0)
    m2_mu, _ = nets.product_of_gaussians(jnp.asarray(mu2), jnp.asarray(var), jnp.asarray(mask))
    np.testing.assert_allclose(m2_mu, m_mu, rtol=1e-6)
    # an all-masked context gives the prior N(0, I)
    e_mu, e_var = nets.product_of_gaussians(jnp.asarray(mu), jnp.asarray(var), jnp.zeros((2, 6)))
    np.testing.assert_array_equal(e_mu, 0.0)
    np.testing.assert_array_equal(e_var, 1.0)


def test_kl_closed_form_and_monte_carlo():
    rng = np.random.default_rng(3)
    mu = rng.normal(size=(4,))
    var = rng.uniform(0.2, 2.5, size=(4,))
    got = float(nets.kl_to_standard_normal(jnp.asarray(mu), jnp.asarray(var)))
    # closed form for multivariate Gaussians: 0.5 (tr(S) + m^T m - k - log det S)
    cov = np.diag(var)
    closed = 0.5 * (np.trace(cov) + mu @ mu - len(mu) - np.log(np.linalg.det(cov)))
    np.testing.assert_allclose(got, closed, rtol=1e-5)
    # Monte Carlo: E_q[log q(x) - log p(x)]
    x = mu + np.sqrt(var) * rng.normal(size=(400_000, 4))
    mc = np.mean(np.sum(_np_log_normal(x, mu, var) - _np_log_normal(x, 0.0, 1.0), axis=1))
    assert abs(mc - got) < 0.02
    # zero exactly at the prior, positive elsewhere
    assert float(nets.kl_to_standard_normal(jnp.zeros(3), jnp.ones(3))) == pytest.approx(0.0)
    assert got > 0


def test_sample_z_statistics():
    mu = jnp.array([1.0, -2.0])
    var = jnp.array([0.25, 4.0])
    keys = jax.random.split(jax.random.PRNGKey(0), 20000)
    z = jax.vmap(lambda k: nets.sample_z(k, mu, var))(keys)
    np.testing.assert_allclose(np.mean(z, 0), mu, atol=0.05)
    np.testing.assert_allclose(np.var(z, 0), var, rtol=0.05)


def test_tanh_gaussian_log_prob_change_of_variables():
    mean, log_std = np.array([0.4, -1.5]), np.array([-0.3, 0.2])
    u = np.array([[0.1, -2.0], [1.7, 0.3], [-0.9, -3.5], [3.0, 0.0]])
    got = np.asarray(
        nets.tanh_gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(u))
    )
    # numerical change of variables: p_a(a) = p_u(u) / |d tanh / du|, derivative by central
    # finite differences in float64
    h = 1e-6
    dtanh = (np.tanh(u + h) - np.tanh(u - h)) / (2 * h)
    ref = np.sum(_np_log_normal(u, mean, np.exp(2 * log_std)) - np.log(dtanh), axis=1)
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4)


def test_tanh_gaussian_density_integrates_to_one_and_matches_histogram():
    mean, log_std = jnp.array([0.7]), jnp.array([0.3])
    # density over a in (-1, 1), evaluated at u = atanh(a)
    a = np.linspace(-1 + 1e-6, 1 - 1e-6, 200_001)
    u = np.arctanh(a)[:, None]
    dens = np.exp(np.asarray(nets.tanh_gaussian_log_prob(mean, log_std, jnp.asarray(u))))
    np.testing.assert_allclose(np.trapezoid(dens, a), 1.0, atol=2e-3)
    # histogram of tanh(u), u ~ N(mean, std^2) sampled in numpy, vs the density
    eps = np.random.default_rng(4).normal(size=200_000)
    samples = np.tanh(0.7 + np.exp(0.3) * eps)
    hist, edges = np.histogram(samples, bins=20, range=(-0.95, 0.95), density=False)
    centres = 0.5 * (edges[1:] + edges[:-1])
    width = edges[1] - edges[0]
    u_c = jnp.asarray(np.arctanh(centres))[:, None]
    pdf = np.exp(np.asarray(nets.tanh_gaussian_log_prob(mean, log_std, u_c)))
    np.testing.assert_allclose(hist / (len(samples) * width), pdf, rtol=0.06, atol=0.01)


@pytest.fixture(scope="module")
def small():
    """One small set of networks shared by the tests below (init is the slow part on CPU)."""
    networks = nets.make_networks(
        5, 3, latent_size=2, encoder_hidden=(8,), actor_hidden=(8,), critic_hidden=(8,)
    )
    return networks, jax.jit(nets.init_params, static_argnums=0)(networks, jax.random.PRNGKey(0))


def test_policy_sample_shapes_range_and_log_prob(small):
    networks, params = small
    obs = jax.random.normal(jax.random.PRNGKey(1), (4, 6, 5))
    z = jnp.ones((4, 1, 2))  # broadcast over the batch dim
    action, logp = nets.policy_sample(networks, params.actor, obs, z, jax.random.PRNGKey(2))
    assert action.shape == (4, 6, 3) and logp.shape == (4, 6)
    assert np.all(np.abs(np.asarray(action)) <= 1.0)
    # log-prob equals the density formula at the pre-tanh sample
    mean, log_std = nets.actor_distribution(networks, params.actor, obs, z)
    u = np.arctanh(np.clip(np.asarray(action, np.float64), -1 + 1e-7, 1 - 1e-7))
    ref = np.sum(
        _np_log_normal(u, np.asarray(mean), np.exp(2 * np.asarray(log_std)))
        - np.log(1 - np.tanh(u) ** 2),
        axis=-1,
    )
    np.testing.assert_allclose(np.asarray(logp), ref, rtol=1e-3, atol=1e-3)
    det = nets.policy_deterministic(networks, params.actor, obs, z)
    np.testing.assert_allclose(det, np.tanh(np.asarray(mean)), rtol=1e-6)


def test_encoder_and_latent_zero_networks(small):
    networks, params = small
    assert networks.context_dim == 5 + 3 + 1 + 5
    ctx = jax.random.normal(jax.random.PRNGKey(1), (5, 7, networks.context_dim))
    mu, var = nets.infer_posterior(networks, params.encoder, ctx)
    assert mu.shape == (5, 2) and var.shape == (5, 2)
    assert np.all(np.asarray(var) > 0)
    mu_n, var_n = networks.encoder.apply(params.encoder, ctx)
    ref_mu, ref_var = _fit_product_by_log_density(
        np.asarray(mu_n[0], np.float64), np.asarray(var_n[0], np.float64)
    )
    np.testing.assert_allclose(np.asarray(mu[0]), ref_mu, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(np.asarray(var[0]), ref_var, rtol=1e-3)

    plain = nets.make_networks(4, 2, latent_size=0, actor_hidden=(8,), critic_hidden=(8,))
    assert plain.encoder is None
    pp = jax.jit(nets.init_params, static_argnums=0)(plain, jax.random.PRNGKey(0))
    assert pp.encoder == {}
    # the actor's first layer takes plain s
    assert pp.actor["params"]["mlp"]["hidden_0"]["kernel"].shape == (4, 8)
    obs = jnp.ones((3, 4))
    a1, _ = nets.policy_sample(plain, pp.actor, obs, None, jax.random.PRNGKey(0))
    a2, _ = nets.policy_sample(plain, pp.actor, obs, jnp.zeros((3, 0)), jax.random.PRNGKey(0))
    np.testing.assert_array_equal(a1, a2)
    assert nets.q_values(plain, pp.critic, obs, jnp.zeros((3, 2)), None).shape == (3, 2)
