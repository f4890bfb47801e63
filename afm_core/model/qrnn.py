"""The quasi-recurrent network (Bradbury et al. 2016; the paper's Appendix A.2): modules only.

Shapes (B batch, T time steps, n inputs, m hidden units, k filter width, N window points):

- ``QRNN`` takes x (B, T, n) batch-first, the (u, u̇) window of the featurizer, and
  returns the forecast (B, horizon, n) of the next ``horizon`` = N // 3 points, the cell
  states c_t of every layer (a list of L tensors (B, T, m)) and the state to carry.
- Inside, every layer is time-major, (T, B, ·): the causal convolution is then one GEMM
  over k contiguous time-shifted slices, and each fo-pool step reads one contiguous
  (B, m) slice.
- State, batch-first: ``state[2 i]`` is layer i's last cell c (B, m), ``state[2 i + 1]``
  its last k - 1 inputs (B, k - 1, n_i). Fed back with the next chunk it makes a stream
  fed chunk by chunk equal one pass over the whole of it.

Layer: Z, F, O = tanh, σ, σ of ONE fused masked convolution of width k (a Linear of
weight (3 m, k n) over the k latest inputs); fo-pooling c_t = f_t ⊙ c_{t-1} +
(1 - f_t) ⊙ z_t, h_t = o_t ⊙ c_t. The forecast is a linear map of the top layer's h at
the last step, the one state that has seen the whole window (our choice: the paper does
not say how its head reads the QRNN).

fo-pool choice. The recurrence is a chain of T small elementwise steps, so at batch 1 it
costs what T kernel launches cost, not arithmetic. ``fo_pool`` therefore either loops
over time (one fused ``addcmul`` a step, TorchScript-friendly) or, for few elements per
step, runs a chunked scan: the sequence is cut into blocks of L ≈ √T steps, every block
is run from zero in parallel (L steps over (T/L, B, m)), then the blocks' starting cells
are carried across (T/L steps over (B, m)) and added back with the blocks' running
product of f: c = cumprod(f) ⊙ c_start + c_local. Only products of f in [0, 1] and the
recurrence itself are computed, never a division by a product or a log of f, so f → 0
(products underflow to 0, which is the right answer) and f → 1 are both safe. Chosen per
call from the shape (``auto_block``): chunked when B m < 1024, the loop otherwise.

Measured on this machine (2-core VM shared with other jobs, so ±30 % and worse at the
large sizes; torch 2.13 CPU, torch.set_num_threads(2), inference_mode, time.perf_counter,
median of 5 calls, 3 for the two largest; about 50 s in all). ms per call of B windows;
n = 2, k = 6, 3 layers. "fo-pool" is the pooling of the three layers alone on random
gates: the eager Python reference, the scripted loop, the scripted chunked scan
(L = ⌈√T⌉). "model" is the whole scripted QRNN with either pooling; windows/s is for
the pooling ``auto_block`` picks.

    B   m     T  | fo-pool: ref  loop  chunked | model: loop  chunked | windows/s
    1   64   300 |         11.9  1.24     0.33 |         2.1      1.1 |  885
    1   64  1500 |         33.9  6.91     1.46 |         9.1      4.8 |  206
   32   64   300 |         11.9  6.68     7.46 |        21.2     25.1 | 1511
   32   64  1500 |         61.2  35.2     64.6 |         171      207 |  187
    1  352   300 |          7.5  1.88     1.03 |        12.8     11.7 |   85
    1  352  1500 |         38.1  9.15     4.95 |        57.5     54.5 |   18
   32  352   300 |            -  30.9     74.3 |         496      441 |   65
   32  352  1500 |            -   294      604 |        2688     2774 |   12

So chunked wins the pooling 1.8-4.7x at batch 1 and the loop wins from about 1000
elements a step (a sweep of the pooling alone at T = 300: B m = 512 even, 1408 loop 1.2
vs 1.5 ms, 11264 loop 7.0 vs 28 ms). At m = 352 the model is GEMM-bound (about 13 GFLOP
a window at T = 1500) and the pooling choice is lost in the noise. The convolution of a
hidden layer alone (m -> 3 m, with bias), ms over four runs at (B, m, T) = (1, 352,
1500) / (32, 64, 1500) / (32, 352, 300): one GEMM over the unfolded taps 21-28 /
53-64 / 157-289; six shifted GEMMs 22-42 / 63-96 / 170-209; nn.Conv1d, batch-first then
made time-major for the pooling, 25-27 / 69-97 / 201-266. For the 2-channel first layer
six shifted GEMMs of depth 2 were far slower (10 vs 0.4 ms at (1, 352, 1500)), so every
layer unfolds.

Training on CPU: the gradient through the recurrence shrinks by f each step back and
passes through float32 denormals, which made a backward GEMM 25x slower; with
torch.set_flush_denormal(True) a training step (B = 25, m = 64, T = 300) took 87 ms
instead of 606 ms. That switch is the trainer's to set (it is process state).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import Tensor, nn

# Below this many elements per time step (batch x hidden) the pooling costs kernel
# launches, not arithmetic, and the chunked scan wins; above it the plain loop does
# (measured: see the module docstring).
CHUNKED_BELOW = 1024


@dataclass(frozen=True)
class QRNNConfig:
    """Everything that rebuilds a :class:`QRNN`; stored in checkpoints via :meth:`to_dict`.

    input_size: channels per time step (2: u and u̇). hidden: units per layer (m).
    layers: stacked QRNN layers. kernel: width k of the masked convolution, in steps.
    points: N, the window length in steps (one drive period, phase-resampled).
    horizon: forecast length in steps; None means N // 3 (the paper's 500 of 1500).
    pool_block: fo-pool block length; -1 chooses from the shape, 0 loops over time.
    """

    input_size: int = 2
    hidden: int = 64
    layers: int = 3
    kernel: int = 6
    points: int = 300
    horizon: int | None = None
    pool_block: int = -1

    def __post_init__(self) -> None:
        # Resolve the default here so a stored config says the number it was built with.
        if self.horizon is None:
            object.__setattr__(self, "horizon", self.points // 3)
        for name in ("input_size", "hidden", "layers", "kernel", "points", "horizon"):
            if getattr(self, name) < 1:
                raise ValueError(f"QRNNConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.pool_block < -1:
            raise ValueError(f"QRNNConfig.pool_block must be >= -1, got {self.pool_block}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (horizon resolved to its number)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> QRNNConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error, not silently dropped."""
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown QRNNConfig keys: {sorted(unknown)}")
        return cls(**d)


def fo_pool_reference(f: Tensor, z: Tensor, c0: Tensor | None = None) -> Tensor:
    """The fo-pool recurrence written out, one step at a time: the slow reference.

    f, z: (T, ...) forget gate in [0, 1] and candidate, time-major. c0: (...) cell before
    step 0, zeros if None. Returns c: (T, ...), c_t = f_t c_{t-1} + (1 - f_t) z_t.
    """
    c = torch.zeros_like(z[0]) if c0 is None else c0
    out = []
    for t in range(f.shape[0]):
        c = f[t] * c + (1 - f[t]) * z[t]
        out.append(c)
    return torch.stack(out) if out else torch.zeros_like(z)


def auto_block(steps: int, per_step: int, chunked_below: int = CHUNKED_BELOW) -> int:
    """fo-pool block length for T = ``steps`` steps of ``per_step`` elements: 0 = loop."""
    # (the threshold is an argument because TorchScript cannot read a module global)
    if per_step >= chunked_below or steps < 16:
        return 0
    # L + T/L sequential steps, fewest at L = √T
    return math.ceil(math.sqrt(steps))


def _fo_pool_loop(f: Tensor, g: Tensor, c: Tensor) -> Tensor:
    """c_t = f_t c_{t-1} + g_t for t = 0..T-1 from c_{-1} = c; g = (1 - f) z precomputed."""
    # unbind, not f[t]: the backward of each f[t] would zero-fill a gradient the size of
    # all of f, T times over (measured: a training step 5x slower at T = 1500)
    fs = f.unbind(0)
    gs = g.unbind(0)
    out: list[Tensor] = []
    for t in range(len(fs)):
        # one fused kernel a step: the loop's cost is its launches
        c = torch.addcmul(gs[t], fs[t], c)
        out.append(c)
    return torch.stack(out)


def _fo_pool_chunked(f: Tensor, g: Tensor, c0: Tensor, block: int) -> Tensor:
    """The same recurrence as a chunked scan in blocks of ``block`` steps (see module doc)."""
    steps = f.shape[0]
    n_blocks = (steps + block - 1) // block
    pad = n_blocks * block - steps
    if pad > 0:
        # padded steps come after the last real one, so they cannot alter c[:T]
        # (pad < block <= T, so f[:pad] is a template of the right shape)
        f = torch.cat([f, torch.ones_like(f[:pad])])
        g = torch.cat([g, torch.zeros_like(g[:pad])])
    fb = f.unflatten(0, [n_blocks, block])
    gb = g.unflatten(0, [n_blocks, block])
    # every block from a zero cell, all blocks at once
    local = _fo_pool_loop(fb.transpose(0, 1), gb.transpose(0, 1), torch.zeros_like(gb[:, 0]))
    local = local.transpose(0, 1)  # (n_blocks, block, ...)
    decay = torch.cumprod(fb, dim=1)  # what survives of the block's starting cell
    # the cell entering each block, carried block to block
    ends = local[:, block - 1].unbind(0)
    through = decay[:, block - 1].unbind(0)
    starts: list[Tensor] = []
    c = c0
    for b in range(n_blocks):
        starts.append(c)
        c = torch.addcmul(ends[b], through[b], c)
    c_in = torch.stack(starts).unsqueeze(1)
    return torch.addcmul(local, decay, c_in).flatten(0, 1)[:steps]


def fo_pool(f: Tensor, z: Tensor, c0: Tensor | None = None, block: int = -1) -> Tensor:
    """Fast fo-pool, TorchScript-compatible; agrees with :func:`fo_pool_reference`.

    f, z: (T, B, m) time-major; c0: (B, m) or None (zeros). block: -1 chooses from the
    shape (:func:`auto_block`), 0 loops over time, L > 0 runs a chunked scan in blocks
    of L steps. Returns c: (T, B, m).
    """
    steps = f.shape[0]
    c = torch.zeros_like(z[0]) if c0 is None else c0
    if steps == 0:
        return torch.zeros_like(z)
    g = (1 - f) * z
    if block < 0:
        block = auto_block(steps, f[0].numel())
    if block == 0 or block >= steps:
        return _fo_pool_loop(f, g, c)
    return _fo_pool_chunked(f, g, c, block)


class QRNNLayer(nn.Module):
    """One QRNN layer, time-major, with its state passed explicitly in and out.

    forward(x (T, B, n), c0 (B, m) or None, conv_state (k - 1, B, n) or None) returns
    h (T, B, m), c (T, B, m) every step's cell, c_last (B, m), and conv_state_out
    (k - 1, B, n): the last k - 1 inputs seen, which the next chunk's convolution needs.
    None means the start of a stream (zero cell, zero history).
    """

    def __init__(self, input_size: int, hidden: int, kernel: int = 6, pool_block: int = -1):
        super().__init__()
        self.input_size = input_size
        self.hidden = hidden
        self.kernel = kernel
        self.pool_block = pool_block
        # ONE fused projection for all three gates (one large GEMM beats three small ones):
        # rows are Z | F | O, column j n + i multiplies input channel i at lag k - 1 - j.
        # nn.Linear's default init is uniform ±1/√(k n), what nn.Conv1d would give. (A
        # Linear, not addmm: TorchScript splits addmm into mm + add, a pass more.)
        self.proj = nn.Linear(kernel * input_size, 3 * hidden)

    def forward(
        self, x: Tensor, c0: Tensor | None = None, conv_state: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        steps, batch = x.shape[0], x.shape[1]
        k, m = self.kernel, self.hidden
        if conv_state is None:
            conv_state = x.new_zeros(k - 1, batch, self.input_size)
        xp = torch.cat([conv_state, x])  # (k - 1 + T, B, n)
        # Masked convolution as one GEMM: step t sees inputs t - k + 1 .. t, never later.
        taps = torch.cat([xp[j : j + steps] for j in range(k)], dim=2)
        gates = self.proj(taps)  # (T, B, 3 m)
        z = torch.tanh(gates[:, :, :m])
        f = torch.sigmoid(gates[:, :, m : 2 * m])
        o = torch.sigmoid(gates[:, :, 2 * m :])
        c = fo_pool(f, z, c0, self.pool_block)
        if steps > 0:
            c_last = c[steps - 1]
        elif c0 is not None:
            c_last = c0
        else:
            c_last = x.new_zeros(batch, m)
        # (xp[-(k - 1):] would be all of xp for k = 1.) Copies, not views: a view would
        # keep the whole (T, B, ·) buffers alive while a stream waits for its next chunk.
        conv_state_out = xp[xp.shape[0] - (k - 1) :].clone()
        return o * c, c, c_last.clone(), conv_state_out


class QRNN(nn.Module):
    """A stack of QRNN layers and a linear forecast head (see the module docstring)."""

    def __init__(self, config: QRNNConfig):
        super().__init__()
        self.config = config
        # plain ints for TorchScript (it does not read the dataclass)
        self.input_size = config.input_size
        self.points = config.points
        self.horizon = int(config.horizon or 0)
        self.layers = nn.ModuleList(
            [
                QRNNLayer(
                    config.input_size if i == 0 else config.hidden,
                    config.hidden,
                    config.kernel,
                    config.pool_block,
                )
                for i in range(config.layers)
            ]
        )
        self.head = nn.Linear(config.hidden, self.horizon * config.input_size)

    def forward(
        self, x: Tensor, state: list[Tensor] | None = None
    ) -> tuple[Tensor, list[Tensor], list[Tensor]]:
        """Forecast after the window x (B, T, n), T >= 1, continuing from ``state``.

        Returns (forecast (B, horizon, n) of steps T .. T + horizon - 1, cells: per layer
        c (B, T, m) as a transposed view, new state for the next chunk). state None
        starts a stream.
        """
        batch = x.shape[0]
        h = x.transpose(0, 1)
        cells: list[Tensor] = []
        new_state: list[Tensor] = []
        for i, layer in enumerate(self.layers):
            c0: Tensor | None = None
            conv: Tensor | None = None
            if state is not None:
                c0 = state[2 * i]
                conv = state[2 * i + 1].transpose(0, 1)
            h, c, c_last, conv_out = layer(h, c0, conv)
            cells.append(c.transpose(0, 1))
            new_state.append(c_last)
            new_state.append(conv_out.transpose(0, 1))
        y = self.head(h[h.shape[0] - 1])
        return y.view(batch, self.horizon, self.input_size), cells, new_state
