"""ConvLSTM dynamics and the conv policy of the VQ-VAE baseline (device world: pure Linen).

After Robine et al. 2020: two stacked ConvLSTM cells over the code grid, each with layer norm
on its gate pre-activations and on the cell state, forget-gate bias +1; cell 1 reads the
quantised latent (D channels) and the one-hot action broadcast over the grid, cell 2 reads
cell 1's output and the action. Heads on cell 2's output and the action: next-code logits per
grid cell (1x1 conv to K), the reward (a scalar, MSE) and the termination (a Bernoulli logit).
Robine et al. predict 3 reward classes and no termination; highway-env's rewards are
continuous and its episodes end on crashes, which the policy must learn to avoid, so both
heads are regressions / logits here. (Their peepholes are left out.)

Time steps: the dynamics state after reading (z_t, a_t) predicts (z_{t+1}, r_{t+1},
terminal_{t+1}); the policy at t reads z_t and the dynamics state before it (which has seen
the past), :class:`ConvPolicy`.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from hanoiworld_jax.nets.layers import LAYER_NORM_EPS

Array = jax.Array
LSTMState = tuple[tuple[Array, Array], ...]
"""((c_1, h_1), (c_2, h_2)): cell and hidden state of each cell, each [N, h, w, C]."""


class PatchConv(nn.Module):
    """A "SAME"-padded 2D convolution computed as shifted slices + one matmul (im2col).

    Same parameters (``kernel`` [k, k, in, out], ``bias``) and output as ``nn.Conv(features,
    (k, k), strides=(s, s), padding="SAME")`` (tested). Why: on XLA:CPU the gradient of a small
    convolution inside a ``lax.scan`` is very slow. Measured on the 2-core CPU for the quick
    ConvLSTM (8x8 grid, 3x3, 32 channels, B16 x T16): the dynamics' forward pass took 0.08 s,
    its gradient 3.0 s as ``nn.Conv``; as slices + matmul the gradient is a few matmuls and
    pads. The patch tensor is k^2 times the input, fine at an 8x8 grid.

    Attributes:
        features: output channels.
        kernel: k.
        stride: s.
        use_bias: add a learned bias.
    """

    features: int
    kernel: int
    stride: int = 1
    use_bias: bool = True

    @nn.compact
    def __call__(self, x: Array) -> Array:
        """[N, H, W, C] -> [N, ceil(H / s), ceil(W / s), features]."""
        n, height, width, channels = x.shape
        k, s = self.kernel, self.stride
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (k, k, channels, self.features)
        )
        out_h, out_w = -(-height // s), -(-width // s)
        pads = []
        for size, out in ((height, out_h), (width, out_w)):
            total = max((out - 1) * s + k - size, 0)  # XLA's "SAME": the extra pixel goes last
            pads.append((total // 2, total - total // 2))
        xp = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
        patches = jnp.concatenate(
            [
                xp[:, i : i + (out_h - 1) * s + 1 : s, j : j + (out_w - 1) * s + 1 : s, :]
                for i in range(k)
                for j in range(k)
            ],
            axis=-1,
        )  # [N, out_h, out_w, (i, j, c)]
        y = patches @ kernel.reshape(k * k * channels, self.features)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,))
        return y


def broadcast_action(action: Array, grid: tuple[int, int]) -> Array:
    """[N, A] -> [N, h, w, A]: the action vector in every grid cell."""
    return jnp.broadcast_to(action[:, None, None, :], action.shape[:1] + grid + action.shape[1:])


class ConvLSTMCell(nn.Module):
    """One ConvLSTM cell with layer-normalised gates.

    Attributes:
        channels: C, hidden channels.
        kernel: spatial kernel size of the input and hidden convolutions.
    """

    channels: int
    kernel: int

    @nn.compact
    def __call__(self, state: tuple[Array, Array], x: Array) -> tuple[tuple[Array, Array], Array]:
        """(c, h) [N, h, w, C] each, x [N, h, w, in] -> ((c', h'), h')."""
        c, h = state
        k = self.kernel
        gates = PatchConv(4 * self.channels, k, use_bias=False, name="conv_x")(x)
        gates = nn.LayerNorm(epsilon=LAYER_NORM_EPS, name="norm_x")(gates)
        hidden = PatchConv(4 * self.channels, k, use_bias=False, name="conv_h")(h)
        gates = gates + nn.LayerNorm(epsilon=LAYER_NORM_EPS, name="norm_h")(hidden)
        i, f, g, o = jnp.split(gates, 4, axis=-1)
        c = jax.nn.sigmoid(f + 1.0) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        c_normed = nn.LayerNorm(epsilon=LAYER_NORM_EPS, name="norm_c")(c)
        h = jax.nn.sigmoid(o) * jnp.tanh(c_normed)
        return (c, h), h


class ConvLSTMDynamics(nn.Module):
    """Two stacked ConvLSTM cells and the next-code, reward and termination heads.

    Attributes:
        channels: hidden channels of each cell (Robine et al.: 128).
        kernel: kernel size (Robine et al.: 5).
        num_codes: K, codebook size (next-code logits per cell).
        head_units: hidden width of the reward and termination MLPs.
        cells: stacked cells (2).
    """

    channels: int
    kernel: int
    num_codes: int
    head_units: int = 256
    cells: int = 2

    @nn.compact
    def __call__(
        self, state: LSTMState, codes: Array, action: Array
    ) -> tuple[LSTMState, dict[str, Array]]:
        """One step.

        Args:
            state: from :func:`zero_state` or the previous step.
            codes: [N, h, w, D] quantised latent z_t (code vectors).
            action: [N, A] one-hot a_t.

        Returns:
            (state', outputs) with ``code_logits`` [N, h, w, K] of z_{t+1}, ``reward`` [N] and
            ``term_logit`` [N] of r_{t+1} and terminal_{t+1}.
        """
        grid = codes.shape[1:3]
        act = broadcast_action(action.astype(jnp.float32), grid)
        x = jnp.concatenate([codes.astype(jnp.float32), act], axis=-1)
        new_state = []
        for i in range(self.cells):
            cell_state, x = ConvLSTMCell(self.channels, self.kernel, name=f"cell{i}")(state[i], x)
            new_state.append(cell_state)
            x = jnp.concatenate([x, act], axis=-1)
        code_logits = nn.Dense(self.num_codes, name="code_head")(x)  # a 1x1 convolution
        # Reward and termination: a narrow 1x1 projection flattened (keeps where things are),
        # then an MLP per head.
        flat = nn.Dense(8, name="head_proj")(x).reshape(x.shape[0], -1)
        outs = {}
        for name in ("reward", "term_logit"):
            y = nn.Dense(self.head_units, use_bias=False, name=f"{name}_hidden")(flat)
            y = nn.silu(nn.LayerNorm(epsilon=LAYER_NORM_EPS, name=f"{name}_norm")(y))
            init = nn.initializers.zeros if name == "reward" else nn.initializers.lecun_normal()
            outs[name] = nn.Dense(1, kernel_init=init, name=f"{name}_out")(y)[..., 0]
        return tuple(new_state), {"code_logits": code_logits, **outs}


def zero_state(batch: int, grid: tuple[int, int], channels: int, cells: int = 2) -> LSTMState:
    """All-zero (c, h) for every cell: the state before an episode's first step."""
    zeros = jnp.zeros((batch,) + grid + (channels,), jnp.float32)
    return tuple((zeros, zeros) for _ in range(cells))


def reset_state(state: LSTMState, is_first: Array) -> LSTMState:
    """Rows with ``is_first`` [N] get the zero state."""
    keep = (~is_first.astype(bool)).astype(jnp.float32)[:, None, None, None]
    return jax.tree.map(lambda x: x * keep, state)


class ConvPolicy(nn.Module):
    """Actor and critic with a shared conv torso on (z_t, h_{t-1}) (after Robine et al.).

    Attributes:
        channels: conv channels (Robine et al.: 64).
        kernel: the second conv's kernel (Robine et al.: 5).
        stride: its stride (1 keeps the grid; 2 halves it, cheaper).
        units: width of the fully connected layer (Robine et al.: 512).
        actions: number of discrete actions.
    """

    channels: int
    kernel: int
    stride: int
    units: int
    actions: int

    @nn.compact
    def __call__(self, codes: Array, hidden: Array) -> tuple[Array, Array]:
        """codes [N, h, w, D], hidden [N, h, w, C] (cell 2's h) -> (logits [N, A], value [N])."""
        x = jnp.concatenate([codes, hidden], axis=-1).astype(jnp.float32)
        x = nn.Dense(self.channels, use_bias=False, name="conv0")(x)  # a 1x1 convolution
        x = nn.silu(nn.LayerNorm(epsilon=LAYER_NORM_EPS, name="norm0")(x))
        x = PatchConv(self.channels, self.kernel, self.stride, use_bias=False, name="conv1")(x)
        x = nn.silu(nn.LayerNorm(epsilon=LAYER_NORM_EPS, name="norm1")(x))
        x = nn.Dense(self.units, use_bias=False, name="fc")(x.reshape(x.shape[0], -1))
        x = nn.silu(nn.LayerNorm(epsilon=LAYER_NORM_EPS, name="norm_fc")(x))
        # Small initial logits: the first policy is near uniform (PPO implementations use 0.01).
        logits = nn.Dense(
            self.actions,
            kernel_init=nn.initializers.variance_scaling(1e-4, "fan_in", "normal"),
            name="logits",
        )(x)
        value = nn.Dense(1, kernel_init=nn.initializers.zeros, name="value")(x)[..., 0]
        return logits, value
