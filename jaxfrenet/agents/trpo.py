"""TRPO (Schulman et al. 2015): natural-gradient steps inside a KL trust region.

The paper's best agent was Stable-Baselines2's TRPO; this follows its update
(OpenAI baselines ``trpo_mpi``) with the sample counts adapted to many
parallel envs.  Read top to bottom: the config, :func:`conjugate_gradient`,
then ``make_learner``, whose ``update`` is

1. a rollout of every env and GAE(lambda = 0.98) advantages, standardised;
2. the surrogate's gradient ``g`` at the current policy;
3. ``x = F^-1 g`` by conjugate gradient, where ``F v`` (the Fisher-vector
   product, i.e. the KL's Hessian at the current policy) is a JVP then a VJP
   of the policy's outputs, linearised once per update;
4. the full step ``sqrt(2 max_kl / x.Fx) x``, halved until the mean
   ``KL(pi_old || pi_new) <= max_kl`` *and* the surrogate improved (else no step);
5. a few epochs of Adam on the value function's squared error.

All of it is ``lax.scan`` / ``fori_loop`` / ``while_loop`` with static shapes,
so ``jax.jit(jax.vmap(train))(keys)`` trains several seeds at once.

::

    env = HighwayEnv("paper")
    train = jax.jit(make_train(TRPOConfig(), env, env.default_params))
    runner_state, metrics = train(jax.random.key(0))
    act = make_policy(runner_state, TRPOConfig(), env)      # act(obs [B, 30, 30], key) -> [B, 3]
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from jaxfrenet.agents import networks, onpolicy
from jaxfrenet.agents.common import Learner, finish_episode_metrics, trainer
from jaxfrenet.agents.onpolicy import RunnerState, actor_critic, flatten_time

__all__ = ["TRPOConfig", "RunnerState", "conjugate_gradient", "gaussian_fisher_vector_product",
           "backtracking_line_search", "validate", "make_learner", "make_train", "make_policy"]


@dataclasses.dataclass(frozen=True)
class TRPOConfig:
    """TRPO hyper-parameters: Stable-Baselines2 defaults (the paper's run), adapted to many envs.

    Published defaults (SB2 ``TRPO``): 1 024 steps per batch, max KL 0.01, 10 CG
    iterations, CG damping 0.01, gamma 0.99, GAE lambda 0.98, entropy 0, value
    function: Adam 3e-4, 3 iterations over minibatches of 128; Fisher-vector
    products on every 5th sample; 10 halvings in the line search.  Why each
    default is what it is: ``docs/experiments/trpo.md``.
    """

    total_timesteps: int = 10_000_000
    """Environment steps per seed, all envs together."""
    num_envs: int = 1024
    """Parallel environments (SB2: 1)."""
    num_steps: int = 8
    """Rollout steps per environment per update (SB2: 1 024 steps of one env)."""
    gamma: float = 0.95
    """Discount factor (published 0.99, under which crawling beats arriving)."""
    gae_lambda: float = 0.98
    """GAE lambda."""
    max_kl: float = 0.01
    """Trust region: the bound on the mean KL of one policy step."""
    cg_iters: int = 10
    """Conjugate-gradient iterations."""
    cg_damping: float = 0.01
    """Damping added to the Fisher-vector product."""
    cg_residual_tol: float = 1e-10
    """Stop conjugate gradient below this residual."""
    line_search_steps: int = 10
    """Backtracking line-search steps."""
    line_search_shrink: float = 0.5
    """Step shrink factor per line-search step."""
    fvp_subsample: int = 5
    """Fisher-vector products on every n-th sample."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient."""
    normalize_advantages: bool = True
    """Standardise the advantages per update (as baselines does)."""
    vf_lr: float = 3e-4
    """Value-function Adam learning rate."""
    vf_iters: int = 3
    """Value-function passes over the batch per update."""
    vf_minibatches: int = 8
    """Value-function minibatches per pass (SB2's count, each 8x larger)."""
    reward_scale: float = 0.1
    """Multiplies rewards for learning (returns ~350 become value targets ~35)."""
    bootstrap_at_goal: bool = False
    """Bootstrap the goal-reaching step as if truncated (the paper: terminal)."""
    # -- network
    encoder: networks.EncoderConfig = networks.encoder_field()
    """The observation encoder (algo.encoder.<key>)."""
    shared_encoder: bool = False
    """Must be False: TRPO steps the policy alone, apart from the value."""
    log_std_init: float = 0.0
    """Initial log standard deviation of the Gaussian policy."""


# The ActorCritic's top-level parameter groups that make up the policy.
_POLICY_KEYS = ("actor_encoder", "mean", "log_std")


def _split(params):
    """``(policy, value)`` parameter dicts of an ``ActorCritic`` (``shared=False``)."""
    p = params["params"]
    return ({k: v for k, v in p.items() if k in _POLICY_KEYS},
            {k: v for k, v in p.items() if k not in _POLICY_KEYS})


def _merge(policy, value):
    return {"params": {**policy, **value}}


def conjugate_gradient(matvec, b, iters: int, residual_tol: float = 1e-10):
    """Solves ``A x = b`` for a symmetric positive-definite ``A`` given as ``matvec``.

    Args:
      matvec: ``v [n] -> A v [n]``.
      b: [n] right-hand side.
      iters: number of iterations (static; exact in ``n`` steps in exact arithmetic).
      residual_tol: once ``|r|^2`` falls below it, the iterate stops changing
        (baselines' early exit, expressed without a data-dependent trip count).
    Returns:
      ``(x [n], residual)`` with ``residual = |b - A x|^2`` as the recursion tracks it.
    """
    def body(_, carry):
        x, r, p, rr = carry
        ap = matvec(p)
        active = rr > residual_tol
        alpha = rr / jnp.where(active, jnp.vdot(p, ap), 1.0)
        x_new = x + alpha * p
        r_new = r - alpha * ap
        rr_new = jnp.vdot(r_new, r_new)
        p_new = r_new + (rr_new / jnp.where(active, rr, 1.0)) * p
        keep = lambda new, old: jnp.where(active, new, old)
        return keep(x_new, x), keep(r_new, r), keep(p_new, p), keep(rr_new, rr)

    x0 = jnp.zeros_like(b)
    x, _, _, rr = jax.lax.fori_loop(0, iters, body, (x0, b, b, jnp.vdot(b, b)))
    return x, rr


def gaussian_fisher_vector_product(dist_params, flat, damping: float = 0.0):
    """``v -> (F + damping I) v``: the Fisher matrix of a diagonal Gaussian policy at ``flat``.

    Args:
      dist_params: ``flat [n] -> (mean [M, A], log_std [A])``, the policy on M
        observations with a state-independent log-std.
      flat: [n] the parameters where F is taken (the old policy).
      damping: added times the identity (CG damping).
    Returns:
      ``fvp(v [n]) -> [n]``.

    F is the Hessian of the mean ``KL(pi_flat || pi_theta)`` at ``theta = flat``.
    There it equals ``J^T M J``: J the Jacobian of (mean, log_std) in the
    parameters and M the Gaussian's Fisher information in those outputs,
    ``1 / sigma^2`` per mean entry and ``2`` per log-std entry, averaged over
    the M samples (which share the log-std).  The map is linearised once and
    its JVP transposed, so each product costs one JVP and one VJP and no
    recomputation of the forward pass.
    """
    (mean, log_std), jvp = jax.linearize(dist_params, flat)
    vjp = jax.linear_transpose(jvp, flat)
    inv_var = jnp.exp(-2.0 * log_std)
    num_samples = mean.size // mean.shape[-1]

    def fvp(v):
        d_mean, d_log_std = jvp(v)
        (fv,) = vjp((d_mean * inv_var / num_samples, 2.0 * d_log_std))
        return fv + damping * v

    return fvp


def backtracking_line_search(surrogate_and_kl, x0, full_step, surrogate0, max_kl: float,
                             steps: int, shrink: float = 0.5):
    """The first of ``x0 + shrink^i full_step``, i = 0 .. steps-1, inside the trust region that improves.

    Args:
      surrogate_and_kl: ``x [n] -> (surrogate, (kl, aux))``, scalars (to maximise / to bound).
      x0: [n] the current parameters; surrogate0: the surrogate there.
      full_step: [n] the natural-gradient step scaled to the trust region's edge.
      max_kl: accept only ``kl <= max_kl``, and only ``surrogate > surrogate0``.
      steps: tries (static bound of a ``while_loop`` that stops at the first success).
    Returns:
      ``(x, accepted, tries, surrogate, kl)``: the accepted parameters (``x0`` if
      none was), whether one was, how many tries ran, and the surrogate and KL
      of the last try.
    """
    def cond(carry):
        i, accepted = carry[0], carry[1]
        return (i < steps) & ~accepted

    def body(carry):
        i = carry[0]
        x = x0 + shrink ** i.astype(jnp.float32) * full_step
        surrogate, (kl, _) = surrogate_and_kl(x)
        ok = (jnp.isfinite(surrogate) & jnp.isfinite(kl) & (kl <= max_kl)
              & (surrogate > surrogate0))
        return i + 1, ok, x, surrogate, kl

    init = (jnp.int32(0), jnp.bool_(False), x0, jnp.asarray(surrogate0, jnp.float32),
            jnp.zeros((), jnp.float32))
    tries, accepted, x, surrogate, kl = jax.lax.while_loop(cond, body, init)
    return jnp.where(accepted, x, x0), accepted, tries, surrogate, kl


def validate(config: TRPOConfig) -> None:
    """Raises ``ValueError`` naming the first field of ``config`` out of range."""
    onpolicy.validate(config, positive_ints=("cg_iters", "line_search_steps", "fvp_subsample", "vf_iters",
                                             "vf_minibatches"),
                      positive=("max_kl", "vf_lr"), nonnegative=("cg_damping", "cg_residual_tol", "ent_coef"))
    if not 0.0 < config.line_search_shrink < 1.0:
        raise ValueError(f"line_search_shrink={config.line_search_shrink!r} must be in (0, 1)")
    if config.shared_encoder:
        raise ValueError("shared_encoder=True: TRPO steps the policy alone and fits the value "
                         "function apart, so they need separate encoders")
    batch = config.num_envs * config.num_steps
    if batch % config.vf_minibatches:
        raise ValueError(f"vf_minibatches={config.vf_minibatches} must divide the batch "
                         f"num_envs * num_steps = {batch}")
    if config.fvp_subsample > batch:
        raise ValueError(f"fvp_subsample={config.fvp_subsample} exceeds the batch "
                         f"num_envs * num_steps = {batch}")


def make_learner(config: TRPOConfig, env, env_params) -> Learner:
    """TRPO as a :class:`~jaxfrenet.agents.common.Learner` on ``env`` (batched API)."""
    validate(config)
    # -- derived sizes, once ---------------------------------------------------
    num_envs, num_steps = config.num_envs, config.num_steps
    batch_size = num_envs * num_steps
    vf_minibatch_size = batch_size // config.vf_minibatches
    num_updates = config.total_timesteps // batch_size

    network = actor_critic(config, env)
    vf_tx = optax.adam(config.vf_lr)

    init = onpolicy.make_init(network, env, env_params, num_envs, lambda params: vf_tx.init(_split(params)[1]))

    def policy_step(policy, value_params, obs, action, old_log_prob, old_mean, adv):
        """Steps the policy parameters; returns ``(policy, stats)``."""
        old_dist = networks.gaussian(old_mean, policy["log_std"])
        flat0, unravel = ravel_pytree(policy)

        def dist_params(flat, obs):
            mean, log_std, _ = network.apply(_merge(unravel(flat), value_params), obs)
            return mean, log_std

        def surrogate_and_kl(flat):
            mean, log_std = dist_params(flat, obs)
            dist = networks.gaussian(mean, log_std)
            ratio = jnp.exp(dist.log_prob(action) - old_log_prob)
            entropy = dist.entropy().mean()
            surrogate = (ratio * adv).mean() + config.ent_coef * entropy
            return surrogate, (old_dist.kl_divergence(dist).mean(), entropy)

        (surr0, (_, entropy)), g = jax.value_and_grad(surrogate_and_kl, has_aux=True)(flat0)

        # Fisher-vector products on every fvp_subsample-th sample (baselines' choice).
        sub_obs = obs[::config.fvp_subsample]
        fisher_vector = gaussian_fisher_vector_product(lambda f: dist_params(f, sub_obs), flat0,
                                                       config.cg_damping)

        step_dir, cg_residual = conjugate_gradient(fisher_vector, g, config.cg_iters,
                                                   config.cg_residual_tol)
        # Largest step along step_dir whose quadratic KL model equals max_kl.
        shs = 0.5 * jnp.vdot(step_dir, fisher_vector(step_dir))
        full_step = step_dir * jnp.sqrt(config.max_kl / jnp.maximum(shs, 1e-12))
        expected = jnp.vdot(g, full_step)

        flat, accepted, steps, surr, kl = backtracking_line_search(
            surrogate_and_kl, flat0, full_step, surr0, config.max_kl, config.line_search_steps,
            config.line_search_shrink)
        stats = {"surrogate_improvement": jnp.where(accepted, surr - surr0, 0.0),
                 "expected_improvement": expected,
                 "approx_kl": jnp.where(accepted, kl, 0.0),
                 "step_accepted": accepted.astype(jnp.float32),
                 "line_search_steps": steps.astype(jnp.float32),
                 "step_size": jnp.where(accepted, config.line_search_shrink ** (steps - 1.0), 0.0),
                 "cg_residual": cg_residual,
                 "grad_norm": jnp.linalg.norm(g),
                 "entropy": entropy}
        return unravel(flat), stats

    def value_loss(value_params, policy, obs, ret):
        _, _, value = network.apply(_merge(policy, value_params), obs)
        return ((value - ret) ** 2).mean()

    def vf_minibatch_step(carry, idx, policy, obs, ret):
        value_params, opt_state = carry
        loss, grads = jax.value_and_grad(value_loss)(value_params, policy, obs[idx], ret[idx])
        updates, opt_state = vf_tx.update(grads, opt_state, value_params)
        return (optax.apply_updates(value_params, updates), opt_state), loss

    def update(runner: RunnerState):
        rng, k_roll, k_vf = jax.random.split(runner.rng, 3)
        env_state, obs, traj, episodes, adv, ret = onpolicy.rollout(network, config, env, env_params, runner, k_roll)
        b_obs, b_action, b_log_prob, b_mean, b_adv, b_ret = flatten_time(
            (traj.obs, traj.action, traj.log_prob, traj.mean, adv, ret), batch_size)
        if config.normalize_advantages:
            b_adv = (b_adv - b_adv.mean()) / (b_adv.std() + 1e-8)

        policy, value_params = _split(runner.params)
        policy, stats = policy_step(policy, value_params, b_obs, b_action, b_log_prob, b_mean, b_adv)

        # Value function: Adam over vf_iters x vf_minibatches on the lambda-returns.
        def epoch(carry, key):
            perm = jax.random.permutation(key, batch_size).reshape(config.vf_minibatches,
                                                                   vf_minibatch_size)
            step = functools.partial(vf_minibatch_step, policy=policy, obs=b_obs, ret=b_ret)
            return jax.lax.scan(step, carry, perm)

        (value_params, vf_opt_state), vf_losses = jax.lax.scan(
            epoch, (value_params, runner.opt_state), jax.random.split(k_vf, config.vf_iters))
        env_steps = runner.env_steps + batch_size
        metrics = {**finish_episode_metrics(episodes), **stats,
                   "value_loss": vf_losses.mean(),
                   "value_mean": traj.value.mean(),
                   "env_steps": env_steps}
        return (RunnerState(_merge(policy, value_params), vf_opt_state, env_state, obs, rng,
                            runner.update + 1, env_steps), metrics)

    return Learner(init=init, update=update, num_updates=num_updates, steps_per_update=batch_size)


make_train = trainer(make_learner)
make_policy = onpolicy.make_policy
