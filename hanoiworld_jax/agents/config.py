"""Configuration of the RSSM world-model agents (HanoiWorld, DreamerV3-pixel): frozen dataclasses.

Three named sizes (:func:`agent_config`):

- ``debug``: tiny, compiles and runs in seconds; for tests.
- ``quick``: sized for the 2-core CPU so that the README's default run fits its budget.
- ``paper``: the paper's world model (deter 512, 32x32 stochastic), B16 x T64, H15.

Values follow the paper where it speaks (loss weights, horizon, lambda, gamma, entropy,
learning rates) and DreamerV3 (2023) where it is silent.
"""

from __future__ import annotations

import dataclasses

from hanoiworld_jax.losses.actor_critic import ActorCriticLossScales
from hanoiworld_jax.losses.world_model import WorldModelLossScales


def _require(condition: bool, name: str, message: str) -> None:
    if not condition:
        raise ValueError(f"{name}: {message}")


@dataclasses.dataclass(frozen=True)
class ActionSpec:
    """The environment's action space as the agent sees it."""

    discrete: bool
    """True: ``size`` actions, batches carry int32 indices [B, T]; False: a box of ``size``
    dimensions in [-1, 1], batches carry float32 [B, T, size]."""
    size: int
    """Number of discrete actions, or action dimensions (highway-env's discrete meta-actions: 5)."""

    def __post_init__(self) -> None:
        _require(self.size >= 1, "ActionSpec.size", f"must be >= 1, got {self.size}")


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    """RSSM, heads and optimiser of the world model."""

    deter: int = 512
    """Width of the GRU's deterministic state h."""
    hidden: int = 256
    """Width of the GRU's input projection of (z_{t-1}, a_{t-1}) and of the prior/posterior MLPs."""
    stoch: int = 32
    """Number of categorical latents in z."""
    classes: int = 32
    """Classes per categorical latent."""
    units: int = 256
    """Hidden width of the decoder, reward and continue MLPs."""
    layers: int = 2
    """Hidden layers of the decoder, reward and continue MLPs."""
    unimix: float = 0.01
    """Uniform mix of the latent categoricals (1%)."""
    initial: str = "learned"
    """Initial RSSM state: "learned" (tanh of a trained vector, DreamerV3) or "zero"."""
    action_input: str = "separate"
    """How a_{t-1} enters the GRU: "separate" (its own normed layer of ``hidden`` units beside
    z_{t-1}'s, as in DreamerV3's 2024 RSSM) or "concat" (one layer on [z_{t-1}, a_{t-1}], the
    2023 code). With "concat" the one-hot action is 1 of S + 1 active inputs and the prior
    barely used it (README, "Deviations from the paper")."""
    cont_reads: str = "feat"
    """What the continue head reads: "feat", (h_t, z_t) as in DreamerV3 and the paper, or
    "stoch", z_t alone (NOT the paper's): h_t, which has not seen o_t, then cannot memorise the
    replayed crashes (README, the thirty-first session)."""
    free_bits: float = 1.0
    """KL floor in nats of eq:L_dyn and eq:L_rep."""
    reward_bins: int = 255
    """Two-hot bins of the reward head (odd)."""
    bins_limit: float = 20.0
    """Bins span [-limit, limit] in symlog space."""
    lr: float = 1e-4
    """Adam learning rate."""
    eps: float = 1e-8
    """Adam epsilon."""
    grad_clip: float = 1000.0
    """Global gradient-norm clip (DreamerV3 2023: 1000)."""
    scales: WorldModelLossScales = WorldModelLossScales()
    """Loss weights: L_pred terms 1, dynamics 0.5, representation 0.1."""

    def __post_init__(self) -> None:
        for name in ("deter", "hidden", "stoch", "classes", "units"):
            value = getattr(self, name)
            _require(value >= 1, f"WorldModelConfig.{name}", f"must be >= 1, got {value}")
        _require(self.classes >= 2, "WorldModelConfig.classes", "must be >= 2")
        _require(self.layers >= 0, "WorldModelConfig.layers", f"must be >= 0, got {self.layers}")
        _require(
            0.0 <= self.unimix < 1.0, "WorldModelConfig.unimix", f"must be in [0, 1): {self.unimix}"
        )
        _require(
            self.initial in ("learned", "zero"),
            "WorldModelConfig.initial",
            f'must be "learned" or "zero", got {self.initial!r}',
        )
        _require(
            self.action_input in ("separate", "concat"),
            "WorldModelConfig.action_input",
            f'must be "separate" or "concat", got {self.action_input!r}',
        )
        _require(
            self.cont_reads in ("feat", "stoch"),
            "WorldModelConfig.cont_reads",
            f'must be "feat" or "stoch", got {self.cont_reads!r}',
        )
        _require(self.free_bits >= 0.0, "WorldModelConfig.free_bits", "must be >= 0")
        _require(
            self.reward_bins >= 3 and self.reward_bins % 2 == 1,
            "WorldModelConfig.reward_bins",
            f"must be odd and >= 3 so that 0 is a bin, got {self.reward_bins}",
        )
        _require(self.bins_limit > 0.0, "WorldModelConfig.bins_limit", "must be > 0")
        _require(self.lr > 0.0, "WorldModelConfig.lr", f"must be > 0, got {self.lr}")
        _require(self.eps > 0.0, "WorldModelConfig.eps", f"must be > 0, got {self.eps}")
        _require(self.grad_clip > 0.0, "WorldModelConfig.grad_clip", "must be > 0")

    @property
    def stoch_size(self) -> int:
        """Flattened size S*K of z."""
        return self.stoch * self.classes

    @property
    def feat_size(self) -> int:
        """Size of the feature f = (h, z) the heads, actor and critic read."""
        return self.deter + self.stoch_size


@dataclasses.dataclass(frozen=True)
class ActorCriticConfig:
    """Imagination, actor, critic, return normalisation and their optimisers."""

    horizon: int = 15
    """Imagination horizon H."""
    discount: float = 0.997
    """gamma, multiplied by the predicted continue."""
    lam: float = 0.95
    """lambda of the lambda-returns."""
    units: int = 256
    """Hidden width of the actor and critic MLPs."""
    layers: int = 2
    """Hidden layers of the actor and critic MLPs."""
    unimix: float = 0.01
    """Uniform mix of the discrete actor's categorical (1%)."""
    min_std: float = 0.1
    """Lower std bound of the continuous actor."""
    max_std: float = 1.0
    """Upper std bound of the continuous actor."""
    entropy: float = 3e-4
    """beta, the actor's entropy coefficient."""
    slow_critic_rate: float = 0.02
    """EMA rate of the slow critic per update."""
    return_norm_rate: float = 0.01
    """EMA rate of the returns' percentile range S."""
    return_norm_low: float = 5.0
    """Lower percentile of the return range."""
    return_norm_high: float = 95.0
    """Upper percentile of the return range."""
    actor_lr: float = 3e-5
    """Actor Adam learning rate."""
    critic_lr: float = 3e-5
    """Critic Adam learning rate."""
    eps: float = 1e-5
    """Adam epsilon of actor and critic (DreamerV3 2023)."""
    grad_clip: float = 100.0
    """Global gradient-norm clip of actor and critic (DreamerV3 2023: 100)."""
    start_stride: int = 1
    """Imagine from every k-th replayed step of each window: T // k starts per window, at a
    random offset in [0, k) drawn per update (with T divisible by k every step is a start equally
    often; else the last T mod k never are). 1 (DreamerV3, the paper) imagines from all B*T
    posterior states; k > 1 cuts the actor-critic half of the update, most of its cost
    (benchmarks/README.md), about k-fold at the price of fewer, less correlated starts."""
    scales: ActorCriticLossScales = ActorCriticLossScales()
    """Loss weights: actor 1, critic 1, slow-critic regulariser 1."""

    def __post_init__(self) -> None:
        _require(self.horizon >= 1, "ActorCriticConfig.horizon", f"must be >= 1: {self.horizon}")
        _require(0.0 < self.discount <= 1.0, "ActorCriticConfig.discount", "must be in (0, 1]")
        _require(0.0 <= self.lam <= 1.0, "ActorCriticConfig.lam", "must be in [0, 1]")
        _require(self.units >= 1, "ActorCriticConfig.units", "must be >= 1")
        _require(self.layers >= 0, "ActorCriticConfig.layers", "must be >= 0")
        _require(0.0 <= self.unimix < 1.0, "ActorCriticConfig.unimix", "must be in [0, 1)")
        _require(
            0.0 < self.min_std <= self.max_std,
            "ActorCriticConfig.min_std",
            f"need 0 < min_std <= max_std, got {self.min_std}, {self.max_std}",
        )
        _require(self.entropy >= 0.0, "ActorCriticConfig.entropy", "must be >= 0")
        _require(
            self.start_stride >= 1,
            "ActorCriticConfig.start_stride",
            f"must be >= 1 (1: imagine from every replayed step): {self.start_stride}",
        )
        for name in ("slow_critic_rate", "return_norm_rate"):
            value = getattr(self, name)
            _require(0.0 < value <= 1.0, f"ActorCriticConfig.{name}", f"must be in (0, 1]: {value}")
        _require(
            0.0 <= self.return_norm_low < self.return_norm_high <= 100.0,
            "ActorCriticConfig.return_norm_low",
            "need 0 <= return_norm_low < return_norm_high <= 100",
        )
        for name in ("actor_lr", "critic_lr", "eps", "grad_clip"):
            value = getattr(self, name)
            _require(value > 0.0, f"ActorCriticConfig.{name}", f"must be > 0, got {value}")


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """A world-model agent: world model, actor-critic, and the replayed batch shape."""

    world_model: WorldModelConfig = WorldModelConfig()
    """RSSM, heads and world-model optimiser."""
    actor_critic: ActorCriticConfig = ActorCriticConfig()
    """Imagination and the actor-critic."""
    batch_size: int = 16
    """B, replayed sequences per update."""
    seq_len: int = 64
    """T, steps per replayed sequence."""

    def __post_init__(self) -> None:
        _require(self.batch_size >= 1, "AgentConfig.batch_size", "must be >= 1")
        _require(self.seq_len >= 1, "AgentConfig.seq_len", "must be >= 1")
        _require(
            self.actor_critic.start_stride <= self.seq_len,
            "ActorCriticConfig.start_stride",
            f"{self.actor_critic.start_stride} exceeds seq_len {self.seq_len}: a window would "
            "give no imagination start; use a stride <= seq_len",
        )


PRESETS: dict[str, AgentConfig] = {
    "debug": AgentConfig(
        world_model=WorldModelConfig(
            deter=32, hidden=32, stoch=4, classes=4, units=32, layers=1, reward_bins=31
        ),
        actor_critic=ActorCriticConfig(horizon=4, units=32, layers=1),
        batch_size=2,
        seq_len=8,
    ),
    # CPU-sized: about 15 GFLOP per update by XLA's count (scan bodies counted once). Measured
    # 1.5 s per update on the 2-core CPU while it was shared (load 8; the 2048^2 matmul ran at
    # 49 of its idle 148 GFLOP/s); idle, that scales to about 0.5 s, i.e. 1-2 thousand updates
    # in 10-15 minutes. Re-measure with the benchmark before relying on it.
    # Actor and critic at 3e-4, not the paper's 3e-5: at 3e-5 the quick actor (2 x 128) needs
    # ~1700 updates to learn a one-step bandit with a reward gap of 1 (174 at 3e-4;
    # tests/agents/test_actor_critic_learns.py), and the quick budget's 875 updates left its
    # entropy at 1.607 of ln 5 = 1.609 on highway-fast (README, "Deviations from the paper").
    # World model at 1e-3, not 1e-4: at 1e-4 its reward head was still constant after the quick
    # budget's 875 updates (held-out correlation 0.08 with the observed reward on a highway-fast
    # replay, crash steps -5 -> +0.27), at 1e-3 it followed the reward (0.74, -5 -> -2.84;
    # experiments/reward_fit.py, README "Deviations from the paper").
    "quick": AgentConfig(
        world_model=WorldModelConfig(
            deter=256, hidden=128, stoch=16, classes=16, units=128, lr=1e-3
        ),
        actor_critic=ActorCriticConfig(units=128, actor_lr=3e-4, critic_lr=3e-4),
        batch_size=16,
        seq_len=32,
    ),
    "paper": AgentConfig(),
}
# ``long``: the quick networks with the world model at lr 3e-4, for the ``long`` run preset's
# 3750 updates (measured when quick's was 1e-4: at 3e-4 with the separate action layer
# highway-fast's held-out curve left the idle floor; long has not been rerun at 1e-3).
PRESETS["long"] = dataclasses.replace(
    PRESETS["quick"],
    world_model=dataclasses.replace(PRESETS["quick"].world_model, lr=3e-4),
)
# ``long-x4``: long with the reward and continue losses also on the prior's features
# (``WorldModelLossScales.reward_prior`` / ``continuation_prior`` at 1; NOT the paper's), the
# world model of the ``long-x4`` run preset's roundabout recipe (README, "Current results").
PRESETS["long-x4"] = dataclasses.replace(
    PRESETS["long"],
    world_model=dataclasses.replace(
        PRESETS["long"].world_model,
        scales=dataclasses.replace(
            PRESETS["long"].world_model.scales, reward_prior=1.0, continuation_prior=1.0
        ),
    ),
)
"""Named sizes; ``paper`` is the dataclass defaults."""


def agent_config(name: str) -> AgentConfig:
    """The named preset ("debug", "quick", "long", "long-x4" or "paper")."""
    if name not in PRESETS:
        raise ValueError(f"unknown agent preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]
