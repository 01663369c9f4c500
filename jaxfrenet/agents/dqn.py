"""Double DQN (van Hasselt et al. 2016) with experience replay, many parallel envs.

The paper's "Discrete RL" agent: double DQN with replay and the same network as
the continuous agent, driving the env's discrete action mode
(``HighwayEnv(..., action_mode="discrete")``: 0 keep, 1 left, 2 right).

Read top to bottom: the config with its published defaults and how each is
adapted to many envs, then ``make_learner`` (derived sizes, ``init``, one
``update`` = one epsilon-greedy step of all ``num_envs`` envs, its transitions
into the replay buffer, then ``gradient_steps`` gradient steps),
``make_train`` and ``make_policy``.  ``lax.scan`` / ``lax.cond`` on static
shapes throughout, so ``jax.jit(jax.vmap(train))(keys)`` trains several seeds
at once.

::

    env = HighwayEnv("paper", action_mode="discrete")
    train = jax.jit(make_train(DQNConfig(), env, env.default_params))
    runner_state, metrics = train(jax.random.key(0))
    act = make_policy(runner_state, DQNConfig(), env)       # act(obs [B, 30, 30], key) -> [B] int32

**Targets** (:func:`double_q_target`): the online network picks the next
action, the target network evaluates it,
``y = r + gamma * (1 - terminated) * Q_target(s', argmax_a Q_online(s', a))``,
with ``s'`` the true next observation (``info["final_obs"]``): truncated
episodes are bootstrapped, terminated ones are not.  ``n_step > 1`` stores
n-step transitions (:func:`~jaxfrenet.agents.replay.nstep_push`) and the
target becomes ``sum_k gamma^k r_k + gamma^m (1 - terminated) Q_target(...)``.
``double_q=False`` gives the original DQN target ``max_a Q_target(s', a)``.

**Loss.**  Huber (``loss="huber"``, delta 1; SB2 / SB3, which the paper's code
base used) by default: a TD error beyond delta gets a constant-size gradient,
so the rare large errors of a collision (-10) or of a stale target do not
dominate a batch.  ``loss="mse"`` is CleanRL's choice.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from jaxfrenet.agents import networks, offpolicy, replay
from jaxfrenet.agents.common import Learner, episode_metrics, finish_episode_metrics, linear_schedule, polyak, trainer
from jaxfrenet.agents.frame_replay import FrameReplay

__all__ = ["DQNConfig", "RunnerState", "make_learner", "make_train", "make_policy", "double_q_target",
           "validate", "LOSSES"]

LOSSES = ("huber", "mse")


@dataclasses.dataclass(frozen=True)
class DQNConfig:
    """Double-DQN hyper-parameters: CleanRL / SB defaults, adapted to many parallel envs.

    Published defaults -- CleanRL ``dqn.py``: Adam 2.5e-4, gamma 0.99, buffer
    10 000, batch 128, learning starts 10 000, one gradient step every 10 env
    steps, hard target copy every 500 env steps (= every 50 gradient steps),
    epsilon 1 -> 0.05 over half the run, MSE loss.  SB2 (the paper's code
    base): Adam 5e-4, buffer 50 000, batch 32, double Q, target every 500
    steps, Huber loss, epsilon 1 -> 0.02 over 10 % of the run.  Why each
    default is what it is: ``docs/experiments/dqn.md``.
    """

    total_timesteps: int = 2_000_000
    """Environment steps per seed, all envs together."""
    # -- many parallel envs: one update = one epsilon-greedy step of every env + gradient_steps steps.
    num_envs: int = 256
    """Parallel environments; each update steps every one of them once."""
    gradient_steps: int = 2
    """Gradient steps per update (CleanRL: one per 10 env steps)."""
    batch_size: int = 256
    """Transitions per gradient step (CleanRL: 128)."""
    buffer_size: int = 262_144
    """Replay transitions kept, rounded up to a multiple of num_envs (CleanRL: 1e4)."""
    learning_starts: int = 10_000
    """Env steps before the first gradient step (CleanRL's)."""
    obs_dtype: str = replay.DEFAULT_OBS_DTYPE
    """Storage dtype of the replay's observations (see jaxfrenet.agents.replay)."""
    obs_storage: str = "auto"
    """Replay observations: full, frames (new rows once, same batches), or auto."""
    max_replay_gib: float = 4.0
    """GiB: refuse replay buffers larger than this, all seeds together."""
    num_seeds: int = 1
    """Seeds trained at once under vmap; here it only budgets the replay's memory."""
    learning_rate: float = 2.5e-4
    """Adam learning rate (CleanRL's)."""
    gamma: float = 0.99
    """Discount factor (the IDM sets the speed, so the agent cannot crawl)."""
    n_step: int = 3
    """Steps per n-step return (Rainbow's 3; 1 is DQN's one-step target)."""
    target_update_interval: int = 50
    """Gradient steps between target updates (CleanRL: every 500 env steps)."""
    tau: float = 1.0
    """Polyak rate of a target update; 1 = the hard copy of CleanRL and SB."""
    double_q: bool = True
    """Double Q-learning targets (the paper's "double DQN")."""
    loss: str = "huber"
    """TD loss: huber (SB's) or mse (CleanRL's)."""
    huber_delta: float = 1.0
    """Huber loss threshold, in scaled Q units."""
    max_grad_norm: float = 10.0
    """Global gradient-norm clip (SB3's DQN default); 0 = none."""
    reward_scale: float = 0.1
    """Multiplies rewards for learning; Q metrics are in these scaled units."""
    # -- epsilon-greedy, linear over env steps
    start_e: float = 1.0
    """Initial exploration rate (epsilon)."""
    end_e: float = 0.05
    """Final exploration rate (CleanRL's; SB2: 0.02)."""
    exploration_fraction: float = 0.5
    """Fraction of the run epsilon decays over (CleanRL's; SB2: 0.1)."""
    # -- network: the continuous agent's encoder (the paper; DDPGConfig's fields), then Q over actions
    encoder: networks.EncoderConfig = networks.encoder_field(mlp_hidden=(256,), mlp_activation="relu")
    """The observation encoder (algo.encoder.<key>)."""
    q_hidden: tuple[int, ...] = (64,)
    """Hidden layers of the Q head after the encoder."""

class RunnerState(NamedTuple):
    """Everything ``update`` carries (a pytree; checkpoint it to resume bit for bit)."""

    params: Any               # online QNetwork variables
    target_params: Any
    opt_state: Any
    buffer: replay.ReplayBuffer | FrameReplay   # as the config's obs_storage resolves on the env
    window: replay.NStepWindow  # the last n_step steps of every env (unused for n_step = 1)
    env_state: Any
    obs: jnp.ndarray          # [num_envs, *obs_shape] observations to act on next
    rng: jnp.ndarray
    env_steps: jnp.ndarray    # int32, env steps done (all envs)
    grad_steps: jnp.ndarray   # int32, gradient steps done


def double_q_target(reward, discount, next_q_online, next_q_target):
    """Double-Q targets ``r + discount * Q_target(s', argmax_a Q_online(s', a))``.

    Args:
      reward: [B] (n-step) rewards.
      discount: [B] ``gamma^n``, or 0 where the episode terminated (no bootstrap).
      next_q_online: [B, A] online-network Q of the next observations (picks the action).
      next_q_target: [B, A] target-network Q of the same observations (evaluates it).
    Returns:
      [B] targets (not stop-gradiented; the caller treats them as constants).
    """
    best = jnp.argmax(next_q_online, axis=-1)
    next_v = jnp.take_along_axis(next_q_target, best[..., None], axis=-1)[..., 0]
    return reward + discount * next_v


def _network(config: DQNConfig, env) -> networks.QNetwork:
    space = env.action_space
    if space.n is None or tuple(env.action_shape) != ():
        raise ValueError(f"DQN needs a discrete action space (action_mode='discrete'); "
                         f"{getattr(env, 'name', type(env).__name__)} has action_shape="
                         f"{env.action_shape}, num_actions={env.num_actions}")
    return networks.QNetwork(int(space.n), networks.encoder_spec(config.encoder, env), tuple(config.q_hidden))


def validate(config: DQNConfig) -> None:
    """Raises ``ValueError`` naming the first field of ``config`` out of range."""
    offpolicy.validate(config, positive_ints=("target_update_interval",), positive=("learning_rate", "huber_delta"),
                       unit=("start_e", "end_e", "exploration_fraction"))
    if config.loss not in LOSSES:
        raise ValueError(f"loss={config.loss!r}; choose one of {LOSSES}")
    if config.tau == 0:
        raise ValueError("tau=0 would never update the target network; use (0, 1]")


def make_learner(config: DQNConfig, env, env_params) -> Learner:
    """Double DQN as a :class:`~jaxfrenet.agents.common.Learner` on ``env`` (batched API)."""
    validate(config)
    # -- derived sizes, once ---------------------------------------------------
    num_envs = config.num_envs
    num_updates = config.total_timesteps // num_envs
    network = _network(config, env)
    num_actions = int(env.action_space.n)
    obs_shape = tuple(env.observation_shape)
    obs_dtype = replay.OBS_DTYPES[config.obs_dtype]
    example = replay.transition_example(obs_shape, obs_dtype, (), jnp.int32)
    layout = offpolicy.replay_layout(config, env, example)
    epsilon = linear_schedule(config.start_e, config.end_e,
                              config.exploration_fraction * config.total_timesteps)
    tx = offpolicy.adam(config.learning_rate, config.max_grad_norm)

    def init(key) -> RunnerState:
        k_net, k_env, rng = jax.random.split(key, 3)
        obs, env_state = env.reset_batch(k_env, env_params, num_envs)
        obs = obs.astype(jnp.float32)
        params = network.init(k_net, obs[:1])
        return RunnerState(params, params, tx.init(params), *layout.init(),
                           env_state, obs, rng, jnp.int32(0), jnp.int32(0))

    def loss_fn(params, target_params, batch):
        """TD loss on a batch; returns ``(loss, mean Q(s, a))``."""
        next_q_target = network.apply(target_params, batch.next_obs)
        if config.double_q:
            next_q_online = network.apply(params, batch.next_obs)
        else:
            next_q_online = next_q_target                  # argmax of the target itself: max
        y = double_q_target(batch.reward * config.reward_scale, batch.discount, next_q_online,
                            next_q_target)
        q = jnp.take_along_axis(network.apply(params, batch.obs), batch.action[:, None], axis=-1)[:, 0]
        td = q - jax.lax.stop_gradient(y)
        if config.loss == "huber":
            loss = optax.huber_loss(td, delta=config.huber_delta).mean()
        else:
            loss = 0.5 * jnp.mean(td ** 2)
        return loss, q.mean()

    def learn(nets, buffer, grad_steps, key):
        """``gradient_steps`` steps; the target follows every ``target_update_interval``-th."""
        def step(carry, key):
            params, target_params, opt_state, count = carry
            batch = replay.as_float32(layout.sample_with_slots(buffer, key, config.batch_size)[0])
            (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, target_params, batch)
            updates, opt_state = tx.update(grads, opt_state, params)
            params = optax.apply_updates(params, updates)
            count = count + 1
            target_params = jax.tree.map(
                lambda new, old: jnp.where(count % config.target_update_interval == 0, new, old),
                polyak(target_params, params, config.tau), target_params)
            return (params, target_params, opt_state, count), (loss, q)

        (params, target_params, opt_state, _), (loss, q) = jax.lax.scan(
            step, (*nets, grad_steps), jax.random.split(key, config.gradient_steps))
        return (params, target_params, opt_state), {"loss": loss.mean(), "q_mean": q.mean()}

    # -- one update: one epsilon-greedy step of all envs, then the gradient steps --
    def update(rs: RunnerState):
        rng, k_explore, k_random, k_env, k_learn = jax.random.split(rs.rng, 5)
        eps = epsilon(rs.env_steps)
        greedy = jnp.argmax(network.apply(rs.params, rs.obs), axis=-1).astype(jnp.int32)
        random = jax.random.randint(k_random, (num_envs,), 0, num_actions, jnp.int32)
        action = jnp.where(jax.random.uniform(k_explore, (num_envs,)) < eps, random, greedy)
        obs, env_state, reward, terminated, truncated, info = env.step_batch(
            k_env, rs.env_state, action, env_params)
        buffer, window = layout.push(rs.buffer, rs.window, rs.obs, action, reward, info["final_obs"],
                                     terminated, info["episode_done"], config.gamma)
        env_steps = rs.env_steps + num_envs
        (params, target_params, opt_state), losses, grad_steps = offpolicy.gated(
            config, env_steps, rs.grad_steps, learn, ("loss", "q_mean"),
            (rs.params, rs.target_params, rs.opt_state), buffer, rs.grad_steps, k_learn)
        new = RunnerState(params, target_params, opt_state, buffer, window, env_state,
                          obs.astype(jnp.float32),
                          rng, env_steps, grad_steps)
        metrics = {**finish_episode_metrics(episode_metrics(info)), **losses, "epsilon": eps,
                   "env_steps": env_steps, "grad_steps": grad_steps}
        return new, metrics

    return Learner(init=init, update=update, num_updates=num_updates, steps_per_update=num_envs)


make_train = trainer(make_learner)

def make_policy(runner_state: RunnerState, config: DQNConfig, env, deterministic: bool = True):
    """``act(obs [..., *obs_shape], key=None) -> action [...]`` int32.

    ``deterministic=True`` is greedy (evaluation); ``False`` is epsilon-greedy
    with the final ``end_e``.
    """
    network = _network(config, env)
    params = runner_state.params
    num_actions = int(env.action_space.n)

    def act(obs, key=None):
        greedy = jnp.argmax(network.apply(params, jnp.asarray(obs, jnp.float32)), axis=-1).astype(jnp.int32)
        if deterministic:
            return greedy
        if key is None:
            raise ValueError("a stochastic policy needs a key")
        k_explore, k_random = jax.random.split(key)
        random = jax.random.randint(k_random, greedy.shape, 0, num_actions, jnp.int32)
        return jnp.where(jax.random.uniform(k_explore, greedy.shape) < config.end_e, random, greedy)

    return act
