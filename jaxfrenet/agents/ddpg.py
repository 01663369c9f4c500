"""DDPG (Lillicrap et al. 2016): deterministic tanh actor, Q critic, replay, many parallel envs.

Read top to bottom: the config with its published defaults and how each is
adapted to many envs, then ``make_learner`` (derived sizes, ``init``, one
``update`` = one batched environment step of all ``num_envs`` envs, its
transitions into the replay buffer, then ``gradient_steps`` gradient steps),
``make_train`` and ``make_policy``.  Everything is ``lax.scan`` / ``lax.cond``
on static shapes, so ``jax.jit(jax.vmap(train))(keys)`` trains several seeds
at once.

::

    env = HighwayEnv("paper")
    train = jax.jit(make_train(DDPGConfig(), env, env.default_params))
    runner_state, metrics = train(jax.random.key(0))
    act = make_policy(runner_state, DDPGConfig(), env)      # act(obs [B, 30, 30], key) -> [B, 3]

**Targets.**  ``y = r + gamma * (1 - terminated) * Q'(s', mu'(s'))`` with ``s'``
the transition's true next observation (``info["final_obs"]``), so a
*truncated* episode is bootstrapped from where it stopped and only a
*terminated* one is not.  With ``n_step > 1`` the stored transitions are
n-step ones (:func:`~jaxfrenet.agents.replay.nstep_push`):
``y = sum_k gamma^k r_k + gamma^m (1 - terminated) Q'(s_m, mu'(s_m))``.
With ``bootstrap_at_goal`` an episode that ends by reaching its goal
(``info["success"]``) is bootstrapped too, like a truncated one: only a
collision or leaving the road ends the return.

**TD3.**  ``twin_critics=True`` learns two critics and takes the smaller
target, ``target_noise > 0`` adds clipped noise to the target action, and
with the default delayed actor (``policy_frequency=2``) both make TD3
(Fujimoto et al. 2018); the actor follows the first critic.

**Asymmetric critic.**  With ``critic_input="state"`` (``"auto"`` picks it
where the env has ``state_features``) the learner sees the env through
:class:`~jaxfrenet.agents.common.PrivilegedObservation`: observations become
``{"obs": o, "state": x}`` with ``x`` the env's exact state (no perception
noise, the other vehicles' relative speeds).  The actor reads ``"obs"`` and
the critic ``"state"``, learning ``Q(x, a)`` while the actor follows
``grad_a Q(x, mu(o))`` (Pinto et al. 2018, "Asymmetric Actor Critic"); the
replay stores both.  The critic only trains the actor, so the trained agent
drives on what it perceives; ``critic_input="observation"`` is the paper's
critic on the observation.

**Demonstrations.**  With a ``demonstrator`` (DDPGfD, Vecerik et al. 2017)
-- ``act(env_state) -> [demo_envs, *action_shape]``, which the front end
builds from a baseline of :mod:`jaxfrenet.agents.baselines` for ``demo="safe"``
/ ``"agile"`` / ``"auto"`` and a caller passes for ``demo="custom"`` -- the
first :func:`demo_envs` envs are driven by it, without noise, for the whole
run, and their transitions go into the one replay beside the actor's (slot
``i`` holds env ``i % num_envs``, so a sampled slot tells whose it is).  The
critic learns from both; the actor's loss adds behaviour cloning towards a
demonstrated action only where the critic rates it above the actor's own (the
Q-filter of Nair et al. 2018), so the actor can follow the demonstrator across
valleys of Q that the deterministic policy gradient, local in the action,
cannot cross (the TwoPeaks probe).  The trained agent drives on the
observation alone.

**Exploration.**  Uniform random actions until ``learning_starts`` env steps
(CleanRL / SB3), then the actor plus Gaussian noise (CleanRL, ``noise="gaussian"``)
or an Ornstein-Uhlenbeck process per environment, reset when its episode
ends (the paper's run, ``noise="ou"``), clipped to the action box.

The replay sizing, warm-up gate, pushing and shared checks are
:mod:`jaxfrenet.agents.offpolicy`'s, as DQN's.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxfrenet.agents import common, networks, offpolicy, replay
from jaxfrenet.agents.common import (
    OBS_KEY,
    STATE_KEY,
    Learner,
    PrivilegedObservation,
    episode_metrics,
    finish_episode_metrics,
    polyak,
    trainer,
)
from jaxfrenet.agents.ddpg_config import CRITIC_INPUTS, DEMOS, NOISES, DDPGConfig, demo_envs, validate
from jaxfrenet.agents.frame_replay import FrameReplay

__all__ = ["DDPGConfig", "RunnerState", "make_learner", "make_train", "make_policy", "validate", "demo_envs",
           "td_target", "smoothed_action", "NETWORKS", "NOISES", "CRITIC_INPUTS", "DEMOS"]

NETWORKS = networks.NETWORKS
# The losses an update reports, without and with a demonstrator (NaN before learning starts).
LOSS_KEYS = {False: ("critic_loss", "actor_loss", "q_mean"),
             True: ("critic_loss", "actor_loss", "q_mean", "bc_fraction")}


class RunnerState(NamedTuple):
    """Everything ``update`` carries (a pytree; checkpoint it to resume bit for bit)."""

    actor_params: Any
    critic_params: Any
    actor_target: Any
    critic_target: Any
    actor_opt: Any
    critic_opt: Any
    buffer: replay.ReplayBuffer | FrameReplay   # as the config's obs_storage resolves on the env
    window: replay.NStepWindow  # the last n_step steps of every env (unused for n_step = 1)
    env_state: Any
    obs: Any                  # [num_envs, *obs_shape] observations to act on next; with
                              # critic_input="state" {"obs": those, "state": state features [num_envs, P]}
    noise: jnp.ndarray        # [num_envs, A] OU state (zeros for Gaussian noise)
    rng: jnp.ndarray          # PRNG key
    env_steps: jnp.ndarray    # int32, env steps done (all envs)
    grad_steps: jnp.ndarray   # int32, critic gradient steps done


# ----------------------------------------------------------------------------- helpers
def _networks(config: DDPGConfig, env):
    space = env.action_space
    if space.n is not None or len(env.action_shape) != 1:
        raise ValueError(f"DDPG needs a continuous action space of shape (A,); "
                         f"{getattr(env, 'name', type(env).__name__)} has action_shape="
                         f"{env.action_shape}, num_actions={env.num_actions}")
    if space.low is None or space.high is None:
        raise ValueError("DDPG needs a bounded action box (action_space.low / high)")
    spec = networks.encoder_spec(config.encoder, env)
    actor = networks.DeterministicActor(env.action_shape[0], spec, tuple(config.actor_hidden))
    if _asymmetric(config, env):
        hidden = tuple(config.state_critic_hidden)
        state_spec = networks.EncoderSpec(kind="mlp", obs_ndim=1, hidden=hidden[:1], activation="relu")
        return actor, networks.QCritic(state_spec, hidden[1:], config.critic_layer_norm)
    critic = networks.QCritic(spec, tuple(config.critic_hidden), config.critic_layer_norm)
    return actor, critic


def _asymmetric(config: DDPGConfig, env) -> bool:
    """Whether the critic learns from ``env.state_features`` (see ``DDPGConfig.critic_input``)."""
    has = hasattr(env, "state_features")
    if config.critic_input == "state" and not has:
        raise ValueError(f"critic_input='state' needs an env with state_features(state, params); "
                         f"{getattr(env, 'name', type(env).__name__)} has none (use critic_input='observation')")
    return has and config.critic_input != "observation"


def _to_env(action, env):
    """Maps the actor's [-1, 1] box affinely onto the env's action box."""
    low, high = env.action_space.low, env.action_space.high
    return low + 0.5 * (action + 1.0) * (high - low)


def _check_demonstrator(config: DDPGConfig, env, env_params, demonstrator) -> int:
    """The envs ``demonstrator`` drives (0 without one); refuses one that ``demo`` does not take."""
    if demonstrator is None:
        if config.demo in ("safe", "agile", "custom"):
            raise ValueError(f"demo={config.demo!r} needs make_learner(..., demonstrator=act), act(env_state) "
                             f"-> [demo_envs, *action_shape] (for the baselines, runs.demonstrator builds it)")
        return 0
    if config.demo == "none":
        raise ValueError("demo='none' takes no demonstrator; pass demo='custom' (or a baseline's name) "
                         "to use yours")
    num_demo = demo_envs(config)
    state_shape = jax.eval_shape(lambda k: env.reset_batch(k, env_params, config.num_envs)[1],
                                 jax.random.key(0))
    got = jax.eval_shape(demonstrator, state_shape)
    if getattr(got, "shape", None) != (num_demo, *env.action_shape):
        raise ValueError(f"the demonstrator returned {getattr(got, 'shape', type(got).__name__)} for "
                         f"num_envs={config.num_envs}; it acts for envs [0, demo_envs): shape "
                         f"({num_demo}, {', '.join(map(str, env.action_shape))}) (ddpg.demo_envs)")
    return num_demo


def smoothed_action(action, key, std: float, clip: float):
    """TD3's target policy smoothing: ``clip(action + clip(N(0, std^2), -clip, clip), -1, 1)``."""
    eps = jnp.clip(std * jax.random.normal(key, action.shape), -clip, clip)
    return jnp.clip(action + eps, -1.0, 1.0)


def td_target(reward, discount, next_q, reward_scale: float):
    """``reward_scale r + discount min_i Q'_i`` with ``next_q`` ``[num_critics, B]``.

    ``discount`` is ``gamma^m (1 - terminated)`` of the (n-step) transition;
    with one critic this is DDPG's target, with two TD3's clipped double Q.
    """
    return reward * reward_scale + discount * next_q.min(axis=0)


# ----------------------------------------------------------------------------- the learner
def make_learner(config: DDPGConfig, env, env_params, demonstrator=None) -> Learner:
    """DDPG as a :class:`~jaxfrenet.agents.common.Learner` on ``env`` (batched API).

    ``demonstrator``: ``act(env_state) -> [demo_envs, *action_shape]``
    actions in [-1, 1] for envs ``[0, demo_envs)`` of the batched env state
    (:func:`demo_envs`); required by ``demo="safe"`` / ``"agile"`` /
    ``"custom"``, optional for ``"auto"``, refused by ``"none"``.
    """
    validate(config)
    num_demo = _check_demonstrator(config, env, env_params, demonstrator)
    # -- derived sizes, once ---------------------------------------------------
    num_envs = config.num_envs
    num_updates = config.total_timesteps // num_envs
    inner_steps = config.gradient_steps // config.policy_frequency   # actor updates per update
    actor, critic = _networks(config, env)
    action_dim = env.action_shape[0]
    obs_dtype = replay.OBS_DTYPES[config.obs_dtype]
    example = replay.transition_example(tuple(env.observation_shape), obs_dtype, (action_dim,), jnp.float32)
    if _asymmetric(config, env):    # observations are {"obs": the actor's, "state": the critic's}
        pair = {OBS_KEY: example.obs,
                STATE_KEY: jax.ShapeDtypeStruct(tuple(env.state_features_shape), obs_dtype)}
        example = example._replace(obs=pair, next_obs=pair)
        env = PrivilegedObservation(env)
        actor_in, critic_in = (lambda o: o[OBS_KEY]), (lambda o: o[STATE_KEY])
    else:
        actor_in = critic_in = lambda o: o
    as_float = lambda obs: jax.tree.map(lambda x: x.astype(jnp.float32), obs)
    layout = offpolicy.replay_layout(config, env, example, structured=_asymmetric(config, env))
    learning_updates = offpolicy.learning_updates(config, num_updates)
    anneal = config.anneal_lr
    actor_tx = offpolicy.adam(config.actor_lr, config.max_grad_norm,
                              learning_updates * inner_steps if anneal else None)
    critic_tx = offpolicy.adam(config.critic_lr, config.max_grad_norm,
                               learning_updates * config.gradient_steps if anneal else None)
    ou = config.noise == "ou"
    num_critics = 2 if config.twin_critics else 1
    demo = num_demo > 0             # a demonstrator drives envs [0, num_demo)
    if demo:
        # Slot i of the buffer holds env i % num_envs (contiguous adds of one row).
        is_demo = lambda slots: (slots % num_envs) < num_demo
        learner_env = jnp.arange(num_envs) >= num_demo

    # Twin critics' parameters are a pair (critic 1, critic 2), applied one
    # after the other; a single critic keeps plain DDPG's parameters (and its
    # checkpoints), and the checkpoints of twin critics keep the pair's layout.
    def q_values(critic_params, obs, action):
        """``[num_critics, B]``: every critic's Q."""
        if num_critics == 1:
            return critic.apply(critic_params, obs, action)[None]
        return jnp.stack([critic.apply(p, obs, action) for p in critic_params])

    def first_critic(critic_params):
        return critic_params if num_critics == 1 else critic_params[0]

    def init_critic(key, obs, action):
        if num_critics == 1:
            return critic.init(key, obs, action)
        return tuple(critic.init(k, obs, action) for k in jax.random.split(key, num_critics))

    def init(key) -> RunnerState:
        k_actor, k_critic, k_env, rng = jax.random.split(key, 4)
        obs, env_state = env.reset_batch(k_env, env_params, num_envs)
        obs = as_float(obs)
        first = jax.tree.map(lambda x: x[:1], obs)
        actor_params = actor.init(k_actor, actor_in(first))
        critic_params = init_critic(k_critic, critic_in(first), jnp.zeros((1, action_dim)))
        return RunnerState(
            actor_params, critic_params, actor_params, critic_params,
            actor_tx.init(actor_params), critic_tx.init(critic_params),
            *layout.init(),
            env_state, obs,
            jnp.zeros((num_envs, action_dim)), rng, jnp.int32(0), jnp.int32(0))

    # -- losses ------------------------------------------------------------------
    def critic_loss(critic_params, actor_target, critic_target, batch, key):
        """Mean squared TD error on a batch (summed over the critics); returns ``(loss, mean Q(s, a))``.

        The target is ``min`` over the target critics (one critic: plain DDPG)
        at the target actor's action, plus clipped Gaussian noise when
        ``target_noise > 0`` (TD3's target policy smoothing).
        """
        next_action = actor.apply(actor_target, actor_in(batch.next_obs))
        if config.target_noise > 0:
            next_action = smoothed_action(next_action, key, config.target_noise, config.target_noise_clip)
        y = td_target(batch.reward, batch.discount,
                      q_values(critic_target, critic_in(batch.next_obs), next_action), config.reward_scale)
        q = q_values(critic_params, critic_in(batch.obs), batch.action)
        return jnp.mean((q - jax.lax.stop_gradient(y)) ** 2) * num_critics, q.mean()

    def actor_loss(actor_params, critic_params, batch, demonstrated):
        """``-Q_1(s, mu(s))``: the first critic only (TD3); returns ``(loss, cloned fraction)``.

        With ``demo``, plus the Q-filtered behaviour cloning term
        ``bc_weight * mean|Q| * mean(keep * |mu(o) - a|^2)``, ``keep`` = the
        transition is ``demonstrated`` and ``Q(s, a) > Q(s, mu(o))`` (Nair et
        al. 2018); ``mean|Q|`` (not differentiated) makes the weight
        independent of Q's scale (TD3+BC).
        """
        cp = first_critic(critic_params)
        action = actor.apply(actor_params, actor_in(batch.obs))
        q = critic.apply(cp, critic_in(batch.obs), action)
        if not demo:
            return -q.mean(), jnp.float32(0.0)
        q_demo = critic.apply(cp, critic_in(batch.obs), batch.action)
        keep = jax.lax.stop_gradient(demonstrated & (q_demo > q)).astype(jnp.float32)
        bc = jnp.mean(keep * jnp.sum((action - batch.action) ** 2, axis=-1))
        scale = jax.lax.stop_gradient(jnp.abs(q).mean())
        return -q.mean() + config.bc_weight * scale * bc, keep.mean()

    def learn(nets, buffer, key):
        """``gradient_steps`` critic steps, an actor + target update after every ``policy_frequency``."""
        def critic_step(carry, key):
            ap, cp, at, ct, ao, co = carry
            # (no split without smoothing: plain DDPG keeps its sampling stream)
            k_sample, k_smooth = jax.random.split(key) if config.target_noise > 0 else (key, key)
            batch, slots = layout.sample_with_slots(buffer, k_sample, config.batch_size)
            batch = replay.as_float32(batch)
            (loss, q), grads = jax.value_and_grad(critic_loss, has_aux=True)(cp, at, ct, batch, k_smooth)
            updates, co = critic_tx.update(grads, co, cp)
            cp = optax.apply_updates(cp, updates)
            return (ap, cp, at, ct, ao, co), (batch, slots, loss, q)

        def block(carry, key):
            carry, (batches, slots, c_loss, q) = jax.lax.scan(
                critic_step, carry, jax.random.split(key, config.policy_frequency))
            ap, cp, at, ct, ao, co = carry
            batch = jax.tree.map(lambda x: x[-1], batches)    # CleanRL: the last critic batch
            demonstrated = is_demo(slots[-1]) if demo else None
            (a_loss, cloned), grads = jax.value_and_grad(actor_loss, has_aux=True)(ap, cp, batch, demonstrated)
            updates, ao = actor_tx.update(grads, ao, ap)
            ap = optax.apply_updates(ap, updates)
            at, ct = polyak(at, ap, config.tau), polyak(ct, cp, config.tau)
            return (ap, cp, at, ct, ao, co), (c_loss.mean(), a_loss, q.mean(), cloned)

        nets, (c_loss, a_loss, q, cloned) = jax.lax.scan(block, nets, jax.random.split(key, inner_steps))
        out = {"critic_loss": c_loss.mean(), "actor_loss": a_loss.mean(), "q_mean": q.mean()}
        if demo:
            out["bc_fraction"] = cloned.mean()
        return nets, out

    # -- one update: one step of all envs, then the gradient steps ----------------
    def update(rs: RunnerState):
        rng, k_rand, k_noise, k_env, k_learn = jax.random.split(rs.rng, 5)
        warm = rs.env_steps < config.learning_starts
        mu = actor.apply(rs.actor_params, actor_in(rs.obs))
        eps = jax.random.normal(k_noise, mu.shape)
        if ou:
            # dx = theta (0 - x) dt + sigma sqrt(dt) dW  (the paper's SB2 process)
            noise = rs.noise - config.ou_theta * rs.noise * config.ou_dt \
                + config.ou_sigma * np.sqrt(config.ou_dt) * eps
        else:
            noise = config.exploration_noise * eps
        explore = jnp.clip(mu + noise, -1.0, 1.0)
        uniform = jax.random.uniform(k_rand, mu.shape, minval=-1.0, maxval=1.0)
        action = jnp.where(warm, uniform, explore)
        if demo:
            action = action.at[:num_demo].set(demonstrator(rs.env_state).astype(action.dtype))
        obs, env_state, reward, terminated, truncated, info = env.step_batch(
            k_env, rs.env_state, _to_env(action, env), env_params)
        done = info["episode_done"]
        if ou:
            noise = jnp.where(done[:, None], 0.0, noise)     # a fresh process per episode
        terminated = common.no_bootstrap(terminated, info, config.bootstrap_at_goal)
        buffer, window = layout.push(rs.buffer, rs.window, rs.obs, action, reward, as_float(info["final_obs"]),
                                     terminated, done, config.gamma)
        env_steps = rs.env_steps + num_envs
        nets = (rs.actor_params, rs.critic_params, rs.actor_target, rs.critic_target,
                rs.actor_opt, rs.critic_opt)
        nets, losses, grad_steps = offpolicy.gated(config, env_steps, rs.grad_steps, learn, LOSS_KEYS[demo],
                                                   nets, buffer, k_learn)
        obs = as_float(obs)
        new = RunnerState(*nets, buffer, window, env_state, obs, noise, rng, env_steps, grad_steps)
        if demo:        # training metrics are the actor's episodes
            info = {**info, "episode_done": info["episode_done"] & learner_env}
        metrics = {**finish_episode_metrics(episode_metrics(info)), **losses,
                   "env_steps": env_steps, "grad_steps": grad_steps}
        return new, metrics

    return Learner(init=init, update=update, num_updates=num_updates, steps_per_update=num_envs)


make_train = trainer(make_learner)

def make_policy(runner_state: RunnerState, config: DDPGConfig, env, deterministic: bool = True):
    """``act(obs [..., *obs_shape], key=None) -> action [..., A]`` in the env's action box.

    ``deterministic=True`` acts with the actor (evaluation); ``False`` adds
    Gaussian noise of std ``exploration_noise`` (whatever the training noise)
    and clips.
    """
    actor, _ = _networks(config, env)
    params = runner_state.actor_params

    def act(obs, key=None):
        a = actor.apply(params, jnp.asarray(obs, jnp.float32))
        if not deterministic:
            if key is None:
                raise ValueError("a stochastic policy needs a key")
            a = jnp.clip(a + config.exploration_noise * jax.random.normal(key, a.shape), -1.0, 1.0)
        return _to_env(a, env)

    return act
