"""DDPG's hyper-parameters (:class:`DDPGConfig`), their checks and the demonstrators' share of the envs.

:mod:`jaxfrenet.agents.ddpg` is the learner; it re-exports everything here.
"""
from __future__ import annotations

import dataclasses

from jaxfrenet.agents import networks, offpolicy, replay

__all__ = ["DDPGConfig", "validate", "demo_envs", "NOISES", "CRITIC_INPUTS", "DEMOS"]

NOISES = ("gaussian", "ou")
CRITIC_INPUTS = ("auto", "state", "observation")
DEMOS = ("auto", "none", "safe", "agile", "custom")


@dataclasses.dataclass(frozen=True)
class DDPGConfig:
    """DDPG hyper-parameters: CleanRL defaults (the paper's where noted), adapted to many envs.

    Published defaults -- CleanRL ``ddpg_continuous_action.py``: gamma 0.99,
    tau 0.005, Adam 3e-4 for actor and critic, batch 256, buffer 1e6,
    learning starts 25 000, Gaussian exploration noise 0.1, actor and target
    update every 2nd critic step, one gradient step per env step.  The paper's
    run (SB2): OU noise sigma 0.5 (theta 0.15, dt 0.01), tau 0.001, batch 128,
    buffer 50 000, actor 1e-4 / critic 1e-3 (Lillicrap et al.'s values).

    The defaults are the paper's agent: it learns from its own driving alone,
    its critic on the observation its actor sees.  ``critic_input="state"``
    (an asymmetric critic) and ``demo="safe"`` (DDPGfD) are named options
    that add information the paper's agent did not have.  Why each default is
    what it is, with the runs that chose it: ``docs/experiments/ddpg.md``.
    """

    total_timesteps: int = 1_000_000
    """Environment steps per seed, all envs together."""
    # -- many parallel envs: one update = one step of every env + gradient_steps gradient steps.
    num_envs: int = 256
    """Parallel environments; each update steps every one of them once."""
    gradient_steps: int = 4
    """Critic gradient steps per update (CleanRL: one per env step)."""
    batch_size: int = 256
    """Transitions per gradient step (the paper's run: 128)."""
    buffer_size: int = 262_144
    """Replay transitions kept, rounded up to a multiple of num_envs (CleanRL: 1e6)."""
    learning_starts: int = 25_000
    """Env steps of uniform random actions before learning starts (CleanRL's)."""
    obs_dtype: str = replay.DEFAULT_OBS_DTYPE
    """Storage dtype of the replay's observations (see jaxfrenet.agents.replay)."""
    obs_storage: str = "auto"
    """Replay observations: full, frames (new rows once, same batches), or auto."""
    max_replay_gib: float = 4.0
    """GiB: refuse replay buffers larger than this, all seeds together."""
    num_seeds: int = 1
    """Seeds trained at once under vmap; here it only budgets the replay's memory."""
    gamma: float = 0.97
    """Discount factor (CleanRL 0.99, under which crawling beat arriving)."""
    n_step: int = 3
    """Steps per n-step return (Rainbow's 3; 1 is DDPG's one-step target)."""
    tau: float = 0.005
    """Soft target-update rate per target update (the paper's run: 0.001)."""
    actor_lr: float = 3e-4
    """Actor Adam learning rate (the paper's run: 1e-4)."""
    critic_lr: float = 1e-3
    """Critic Adam learning rate (CleanRL: 3e-4)."""
    anneal_lr: bool = True
    """Decay both learning rates linearly to 0 over the run (CleanRL: constant)."""
    policy_frequency: int = 2
    """Critic steps per actor and target update; divides gradient_steps."""
    max_grad_norm: float = 0.0
    """Global gradient-norm clip; 0 = none (CleanRL, SB2)."""
    reward_scale: float = 0.1
    """Multiplies rewards for learning; Q metrics are in these scaled units."""
    # -- exploration
    noise: str = "gaussian"
    """Exploration noise: gaussian (CleanRL) or ou (the paper's run)."""
    exploration_noise: float = 0.1
    """Std of the Gaussian action noise, in units of the [-1, 1] action box."""
    ou_sigma: float = 0.5
    """Ornstein-Uhlenbeck noise scale, reset each episode (the paper's run)."""
    ou_theta: float = 0.15
    """Ornstein-Uhlenbeck mean reversion (the paper's run)."""
    ou_dt: float = 0.01
    """Ornstein-Uhlenbeck time step (the paper's run)."""
    # -- TD3 (Fujimoto et al. 2018), off by default; with policy_frequency 2 all three make TD3.
    twin_critics: bool = False
    """Clipped double Q: the target takes the smaller of two critics (TD3)."""
    target_noise: float = 0.0
    """Target-policy smoothing std in action units; 0 = off (TD3: 0.2)."""
    target_noise_clip: float = 0.5
    """Clip of the target smoothing noise, in action units (TD3's)."""
    # -- networks: actor and critic have their own encoders (the paper's DDPG: each its own copy).
    encoder: networks.EncoderConfig = networks.encoder_field(mlp_hidden=(256,), mlp_activation="relu")
    """The observation encoder (algo.encoder.<key>)."""
    actor_hidden: tuple[int, ...] = (64, 64)
    """The actor's hidden layers after its encoder (the paper's heads)."""
    critic_hidden: tuple[int, ...] = (64, 64)
    """The observation critic's hidden layers after its encoder (the paper's heads)."""
    critic_layer_norm: bool = True
    """LayerNorm before each critic hidden ReLU (RLPD, BRO; not in the paper)."""
    bootstrap_at_goal: bool = True
    """Bootstrap the goal-reaching step as if truncated (the paper: terminal)."""
    # -- asymmetric actor-critic (Pinto et al. 2018): only the actor drives, on the observation.
    critic_input: str = "observation"
    """Critic learns from: observation (the paper's), state (exact), or auto."""
    state_critic_hidden: tuple[int, ...] = (128, 128, 128)
    """State critic's MLP layers; the action joins before the last."""
    # -- demonstrations (DDPGfD, Vecerik et al. 2017; the Q-filter of Nair et al. 2018)
    demo: str = "none"
    """Demonstrating baseline: none, safe, agile, auto, or custom (DDPGfD)."""
    demo_fraction: float = 0.25
    """Share of the envs the demonstrator drives (envs [0, demo_envs))."""
    bc_weight: float = 0.4
    """Q-filtered cloning weight on |mu(o) - a|^2 (TD3+BC's 1 / 2.5)."""

def demo_envs(config: DDPGConfig) -> int:
    """How many envs a demonstrator drives (envs ``[0, demo_envs)``): ``round(demo_fraction *
    num_envs)``, at least 1, the actor at least one; 0 for ``demo="none"`` or a single env."""
    n = config.num_envs
    if config.demo == "none" or n < 2:
        return 0
    return int(min(max(round(config.demo_fraction * n), 1), n - 1))


def validate(config: DDPGConfig) -> None:
    """Raises ``ValueError`` naming the first field of ``config`` out of range."""
    offpolicy.validate(config, positive_ints=("policy_frequency",), positive=("actor_lr", "critic_lr"),
                       nonnegative=("exploration_noise", "ou_sigma", "ou_theta", "ou_dt", "target_noise",
                                    "target_noise_clip", "bc_weight"))
    for name, allowed in (("noise", NOISES), ("critic_input", CRITIC_INPUTS), ("demo", DEMOS)):
        if getattr(config, name) not in allowed:
            raise ValueError(f"{name}={getattr(config, name)!r}; choose one of {allowed}")
    if len(config.state_critic_hidden) < 2 or min(config.state_critic_hidden) < 1:
        raise ValueError(f"state_critic_hidden={tuple(config.state_critic_hidden)} needs at least two "
                         f"positive layer sizes (the state layer, then the layers the action joins)")
    if config.demo in ("safe", "agile", "custom") and config.num_envs < 2:
        raise ValueError(f"demo={config.demo!r} needs num_envs >= 2 (one for the demonstrator, one "
                         f"for the actor); num_envs={config.num_envs}")
    if not 0.0 < config.demo_fraction < 1.0:
        raise ValueError(f"demo_fraction={config.demo_fraction} must be in (0, 1): the demonstrator "
                         f"drives that share of the envs, the actor the others")
    if config.gradient_steps % config.policy_frequency:
        raise ValueError(f"policy_frequency={config.policy_frequency} must divide "
                         f"gradient_steps={config.gradient_steps}")
