"""Sound bound propagation through one GRU cell and the command MLP, in float64.

The trusted core of :mod:`teamdfa.verify.certify`: given a box of hidden states (and a box
of projected commands), an enclosure of every hidden state one step of PyTorch's GRU cell
can produce,

    r = sigma(W_ir x + b_ir + W_hr h + b_hr),  z = sigma(W_iz x + b_iz + W_hz h + b_hz),
    n = tanh(W_in x + b_in + r * (W_hn h + b_hn)),  h' = (1 - z) * n + z * h.

Two domains (Moore 1966 interval arithmetic; affine forms / zonotopes with the DeepZ
relaxation of Singh et al., NeurIPS 2018, for sigmoid and tanh):

* :func:`interval_step`: matrix products by center/radius (``|W| r``), monotone
  nonlinearities at the endpoints, exact ranges of the products ``r * (W_hn h + b_hn)`` and
  ``(1 - z) * n + z * h`` for independent factors;
* :func:`zonotope_step`: the hidden box as an affine form ``c + diag(rad) eps``; the
  pre-activations are then exact, each nonlinearity is the tightest parallel band of slope
  ``min(f'(l), f'(u))``, products keep their linear part and bound the quadratic rest, so
  correlations between the gates and ``h`` cancel where intervals add them up.

Quantized states (:attr:`~teamdfa.extract.model.DistillerConfig.state_levels` ``= L``):
the step ends with ``h' <- round(L h') / L``, elementwise and nondecreasing, so both
enclosures end with it applied to their lower and upper bounds. ``L`` is a power of two:
the scaling, the rounding and the grid values are exact, and an enclosure that does not
straddle a rounding threshold becomes a single grid point.

Soundness against rounding: every sum of ``k`` products gets the a-priori error bound
``gamma_k (|W| (|c| + r) + |b|)`` (Higham, Thm. 3.5) with the unit roundoff ``u`` of the
*evaluation* precision (``float64`` by default, ``float32`` for float32 inference),
counted three times (the computed center, the computed radius and the model's own
evaluation at any point of the box), and every elementwise result is widened by a few
``u`` relative plus the smallest normal number. The enclosures therefore contain the
real-arithmetic GRU step and its floating-point evaluation in that precision.

Examples:
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> cell = CellWeights.random(hidden=4, n_inputs=3, rng=rng)
    >>> lo, hi = np.full((1, 4), -0.1), np.full((1, 4), 0.1)
    >>> gates = cell.input_gates(np.eye(3), np.zeros(2))  # three one-hot letters
    >>> img_lo, img_hi = interval_step(cell, lo, hi, gates, np.zeros_like(gates), 2.0**-53)
    >>> img_lo.shape, bool((img_lo <= img_hi).all())
    ((1, 3, 4), True)
    >>> point = cell.step(np.zeros((3, 4)), gates)
    >>> bool(((img_lo[0] <= point) & (point <= img_hi[0])).all())
    True
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "UNIT_ROUNDOFF",
    "CellWeights",
    "affine_bounds",
    "decoder_margins",
    "interval_step",
    "mlp_bounds",
    "zonotope_step",
]

#: Unit roundoff of each evaluation precision the enclosures are valid for.
UNIT_ROUNDOFF = {"float64": 2.0**-53, "float32": 2.0**-24}

_U64 = 2.0**-53
_TINY = np.finfo(np.float64).tiny
#: Relative widening of each elementwise result, in units of ``u``.
_SLOP = 8.0


@dataclass(frozen=True)
class CellWeights:
    """The float64 weights of a distiller's GRU cell, decoder and command MLP.

    Attributes:
        w_ih: ``(3H, E + C)`` input weights (rows r, z, n; columns events then command).
        w_hh: ``(3H, H)`` recurrent weights.
        b_ih, b_hh: ``(3H,)`` biases.
        n_events: E, the number of event columns of the input.
        x_init: ``(H,)`` the state before step 0.
        dec_w: ``(S, H)`` decoder weights; ``dec_b``: ``(S,)``.
        mlp: the command MLP's ``(weight, bias)`` pairs, ReLU between them.
        no_event: the input column of ``"No event"`` (the step-0 input).
        levels: the state grid ``k / levels`` (0: continuous), see :meth:`quantize`.
    """

    w_ih: np.ndarray
    w_hh: np.ndarray
    b_ih: np.ndarray
    b_hh: np.ndarray
    n_events: int
    x_init: np.ndarray
    dec_w: np.ndarray
    dec_b: np.ndarray
    mlp: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    no_event: int = -1
    levels: int = 0

    @property
    def hidden(self) -> int:
        return self.w_hh.shape[1]

    @classmethod
    def from_model(cls, model) -> CellWeights:
        """Copy the weights of a :class:`~teamdfa.extract.model.Distiller` (float64)."""
        import torch

        def arr(t: torch.Tensor) -> np.ndarray:
            return t.detach().cpu().to(torch.float64).numpy().copy()

        gru = model.gru
        layers = [m for m in model.command_mlp if isinstance(m, torch.nn.Linear)]
        return cls(
            w_ih=arr(gru.weight_ih_l0),
            w_hh=arr(gru.weight_hh_l0),
            b_ih=arr(gru.bias_ih_l0),
            b_hh=arr(gru.bias_hh_l0),
            n_events=len(model.config.events),
            x_init=arr(model.initial_state).reshape(-1),
            dec_w=arr(model.decoder.weight),
            dec_b=arr(model.decoder.bias),
            mlp=tuple((arr(m.weight), arr(m.bias)) for m in layers),
            no_event=list(model.config.events).index("No event"),
            levels=int(model.config.state_levels),
        )

    @classmethod
    def random(cls, hidden: int, n_inputs: int, rng: np.random.Generator, scale: float = 1.0):
        """Random weights (tests and doctests): ``n_inputs`` events, a 2-d command."""
        h3 = 3 * hidden
        return cls(
            w_ih=scale * rng.normal(size=(h3, n_inputs + 2)),
            w_hh=scale * rng.normal(size=(h3, hidden)) / np.sqrt(hidden),
            b_ih=rng.normal(size=h3),
            b_hh=rng.normal(size=h3),
            n_events=n_inputs,
            x_init=np.zeros(hidden),
            dec_w=rng.normal(size=(2, hidden)),
            dec_b=np.zeros(2),
            mlp=((np.eye(2), np.zeros(2)),),
            no_event=n_inputs - 1,
        )

    def input_gates(
        self, letters: np.ndarray, command: np.ndarray, command_radius: np.ndarray | None = None
    ) -> np.ndarray:
        """Nominal input pre-activations ``(L, 3H)`` of letter vectors ``(L, E)`` and a
        projected command ``(C,)`` (``command_radius`` is ignored here, see
        :meth:`input_gate_bounds`)."""
        return self.input_gate_bounds(letters, command, command_radius, _U64)[0]

    def input_gate_bounds(
        self,
        letters: np.ndarray,
        command: np.ndarray,
        command_radius: np.ndarray | None,
        u: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Center and radius ``(L, 3H)`` of ``W_ih [x ; c] + b_ih`` for each letter ``x``
        and every command ``c`` in the box ``command +- command_radius``."""
        letters = np.atleast_2d(np.asarray(letters, dtype=np.float64))
        command = np.asarray(command, dtype=np.float64)
        radius_c = np.zeros_like(command) if command_radius is None else command_radius
        inputs = np.concatenate(
            [letters, np.broadcast_to(command, (len(letters), command.size))], 1
        )
        radius = np.concatenate([np.zeros_like(letters), np.broadcast_to(radius_c, inputs[:, self.n_events :].shape)], 1)  # fmt: skip
        return affine_bounds(self.w_ih, inputs, radius, self.b_ih, u)

    def command_generators(self, command_radius: np.ndarray | None) -> np.ndarray | None:
        """``(3H, C)`` generators ``W_ic diag(radius)`` of the input pre-activations over a
        command box (``None`` for a point command): shared symbols of :func:`zonotope_step`."""
        if command_radius is None or not np.any(command_radius):
            return None
        return self.w_ih[:, self.n_events :] * np.asarray(command_radius)[None, :]

    def _gates(self, hidden: np.ndarray, input_gates: np.ndarray):
        """``(r, z, n, W_hn h + b_hn)`` of one step at ``hidden (B, H)``."""
        size = self.hidden
        gh = hidden @ self.w_hh.T + self.b_hh
        with np.errstate(over="ignore"):
            r = 1 / (1 + np.exp(-(input_gates[:, :size] + gh[:, :size])))
            z = 1 / (1 + np.exp(-(input_gates[:, size : 2 * size] + gh[:, size : 2 * size])))
        a_n = gh[:, 2 * size :]
        return r, z, np.tanh(input_gates[:, 2 * size :] + r * a_n), a_n

    def quantize(self, hidden: np.ndarray) -> np.ndarray:
        """The state grid: ``round(levels * h) / levels`` (half to even, as ``torch.round``;
        nondecreasing, so it maps the bounds of an enclosure to bounds); identity at 0."""
        if not self.levels:
            return hidden
        return np.round(hidden * self.levels) / self.levels

    def step(self, hidden: np.ndarray, input_gates: np.ndarray) -> np.ndarray:
        """Plain float64 GRU step (no bounds): ``hidden (B, H)``, ``input_gates (B, 3H)``."""
        _, z, n, _ = self._gates(hidden, input_gates)
        return self.quantize((1 - z) * n + z * hidden)

    def jacobian(self, hidden: np.ndarray, input_gates: np.ndarray) -> np.ndarray:
        """``(B, H, H)`` Jacobians ``d h' / d h`` of :meth:`step` at ``hidden (B, H)``:

        ``diag(z) + diag(1 - z) diag(1 - n^2) (diag(r) W_hn + diag(W_hn h + b_hn) R')
        + diag(h - n) Z'``, with ``R' = diag(r (1 - r)) W_hr``, ``Z' = diag(z (1 - z)) W_hz``.

        For a quantized state (``levels > 0``) this is the Jacobian of the cell before the
        rounding (the rounded step is piecewise constant: its own Jacobian is 0 wherever it
        exists).
        """
        size = self.hidden
        r, z, n, a_n = self._gates(hidden, input_gates)
        w_r, w_z, w_n = (self.w_hh[k * size : (k + 1) * size] for k in range(3))
        d_r = (r * (1 - r))[..., None] * w_r
        d_z = (z * (1 - z))[..., None] * w_z
        d_pre = r[..., None] * w_n + a_n[..., None] * d_r
        d_n = (1 - n**2)[..., None] * d_pre
        jac = (1 - z)[..., None] * d_n + (hidden - n)[..., None] * d_z
        jac[:, np.arange(size), np.arange(size)] += z
        return jac


# ------------------------------------------------------------------ affine maps
def affine_bounds(
    weight: np.ndarray, center: np.ndarray, radius: np.ndarray, bias: np.ndarray, u: float
) -> tuple[np.ndarray, np.ndarray]:
    """Center and radius of ``weight @ x + bias`` over the box ``center +- radius``.

    Args:
        weight: ``(m, n)``; center, radius: ``(B, n)`` (radius >= 0); bias: ``(m,)``.
        u: unit roundoff of the evaluation precision.

    Returns:
        ``(B, m)`` center and radius; the radius covers the rounding of this computation
        and of any evaluation of the map at a point of the box in precision ``u``.
    """
    abs_w = np.abs(weight)
    out_center = center @ weight.T + bias
    out_radius = radius @ abs_w.T
    k = weight.shape[1] + 2
    gamma = k * max(u, _U64) / (1 - k * max(u, _U64))
    magnitude = (np.abs(center) + radius) @ abs_w.T + np.abs(bias)
    out_radius = (out_radius + 3 * gamma * magnitude) * (1 + 4 * _U64) + _TINY
    return out_center, out_radius


def _to_interval(center: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.nextafter(center - radius, -np.inf), np.nextafter(center + radius, np.inf)


def _widen(lo: np.ndarray, hi: np.ndarray, u: float) -> tuple[np.ndarray, np.ndarray]:
    """Widen an elementwise result by ``_SLOP * u`` relative plus the tiny normal."""
    slop = _SLOP * max(u, _U64)
    return lo - slop * np.abs(lo) - _TINY, hi + slop * np.abs(hi) + _TINY


def _sigmoid(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        return 1 / (1 + np.exp(-x))


def _monotone(f, lo, hi, u, low_limit, high_limit):
    out_lo, out_hi = _widen(f(lo), f(hi), u)
    return np.maximum(out_lo, low_limit), np.minimum(out_hi, high_limit)


def _product(alo, ahi, blo, bhi, u):
    """Exact range of ``a * b`` over two intervals, widened for rounding."""
    p = np.stack([alo * blo, alo * bhi, ahi * blo, ahi * bhi])
    return _widen(p.min(0), p.max(0), u)


# ---------------------------------------------------------------- interval step
def interval_step(
    cell: CellWeights,
    lo: np.ndarray,
    hi: np.ndarray,
    gates_center: np.ndarray,
    gates_radius: np.ndarray,
    u: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Interval enclosure of one GRU step for every box and every letter.

    Args:
        cell: the weights.
        lo, hi: ``(B, H)`` boxes of hidden states.
        gates_center, gates_radius: ``(L, 3H)`` input pre-activations per letter (see
            :meth:`CellWeights.input_gate_bounds`).
        u: unit roundoff of the evaluation precision.

    Returns:
        ``(B, L, H)`` lower and upper bounds of ``h'`` over ``h`` in box ``b``, letter ``l``.
    """
    size = cell.hidden
    center, radius = (hi + lo) / 2, (hi - lo) / 2
    radius = np.nextafter(np.maximum(radius, np.maximum(hi - center, center - lo)), np.inf)
    gh_c, gh_r = affine_bounds(cell.w_hh, center, radius, cell.b_hh, u)  # (B, 3H)
    gh_lo, gh_hi = _to_interval(gh_c, gh_r)
    gi_lo, gi_hi = _to_interval(gates_center, gates_radius)  # (L, 3H)

    def added(a_lo, a_hi, b_lo, b_hi):
        return _widen(a_lo[:, None] + b_lo[None], a_hi[:, None] + b_hi[None], u)

    rz_lo, rz_hi = added(gh_lo[:, : 2 * size], gh_hi[:, : 2 * size],
                         gi_lo[:, : 2 * size], gi_hi[:, : 2 * size])  # fmt: skip
    gates_lo, gates_hi = _monotone(_sigmoid, rz_lo, rz_hi, u, 0.0, 1.0)
    r_lo, r_hi = gates_lo[..., :size], gates_hi[..., :size]
    z_lo, z_hi = gates_lo[..., size:], gates_hi[..., size:]
    an_lo, an_hi = gh_lo[:, None, 2 * size :], gh_hi[:, None, 2 * size :]
    prod_lo, prod_hi = _product(r_lo, r_hi, an_lo, an_hi, u)
    pre_lo, pre_hi = _widen(prod_lo + gi_lo[None, :, 2 * size :],
                            prod_hi + gi_hi[None, :, 2 * size :], u)  # fmt: skip
    n_lo, n_hi = _monotone(np.tanh, pre_lo, pre_hi, u, -1.0, 1.0)
    h_lo, h_hi = lo[:, None, :], hi[:, None, :]
    # h' = (1 - z) n + z h is increasing in n and h for z in [0, 1] and linear in z: its
    # range over the three intervals is attained at the endpoints of z.
    lows = [(1 - z) * n_lo + z * h_lo for z in (z_lo, z_hi)]
    highs = [(1 - z) * n_hi + z * h_hi for z in (z_lo, z_hi)]
    out_lo, out_hi = _widen(np.minimum(*lows), np.maximum(*highs), u)
    return cell.quantize(out_lo), cell.quantize(out_hi)


# ---------------------------------------------------------------- zonotope step
@dataclass
class _Form:
    """Affine forms per coordinate: ``center + gens @ eps + err * delta``.

    ``center (..., H)``, ``gens (..., H, m)`` over shared symbols ``eps in [-1, 1]^m``,
    ``err (..., H) >= 0`` lumps every coordinate-private symbol (sound for sums and
    products by the triangle inequality).
    """

    center: np.ndarray
    gens: np.ndarray
    err: np.ndarray

    def radius(self) -> np.ndarray:
        return np.abs(self.gens).sum(-1) + self.err

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return _to_interval(self.center, self.radius() * (1 + 4 * _U64) + _TINY)


def _rounded(form: _Form, u: float) -> _Form:
    """Add the rounding error of the operation that made ``form`` to its error term."""
    magnitude = np.abs(form.center) + form.radius()
    return _Form(form.center, form.gens, form.err + _SLOP * max(u, _U64) * magnitude + _TINY)


def _relax(form: _Form, f, derivative, u: float) -> _Form:
    """DeepZ: ``f(x) in lambda x + mu +- beta`` on ``[l, u]``, ``lambda = min(f'(l), f'(u))``
    (f' is unimodal, so ``f(x) - lambda x`` increases on the interval)."""
    lo, hi = form.bounds()
    slope = np.minimum(derivative(lo), derivative(hi)) * (1 - 4 * _U64)
    slope = np.maximum(slope, 0.0)
    g_lo, _ = _widen(f(lo) - slope * lo, f(lo) - slope * lo, u)
    _, g_hi = _widen(f(hi) - slope * hi, f(hi) - slope * hi, u)
    mu = (g_lo + g_hi) / 2
    beta = np.maximum(g_hi - mu, mu - g_lo)
    out = _Form(slope * form.center + mu, slope[..., None] * form.gens, slope * form.err + beta)
    return _rounded(out, u)


def _times(a: _Form, b: _Form, u: float) -> _Form:
    """Product of affine forms: linear part kept, quadratic rest bounded."""
    rest = (np.abs(a.gens).sum(-1) + a.err) * (np.abs(b.gens).sum(-1) + b.err)
    gens = a.center[..., None] * b.gens + b.center[..., None] * a.gens
    err = np.abs(a.center) * b.err + np.abs(b.center) * a.err + rest
    return _rounded(_Form(a.center * b.center, gens, err), u)


def _sigmoid_derivative(x: np.ndarray) -> np.ndarray:
    s = _sigmoid(x)
    return s * (1 - s)


def _tanh_derivative(x: np.ndarray) -> np.ndarray:
    return 1 - np.tanh(x) ** 2


def zonotope_step(
    cell: CellWeights,
    lo: np.ndarray,
    hi: np.ndarray,
    gates_center: np.ndarray,
    gates_radius: np.ndarray,
    u: float,
    command_gens: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Zonotope (affine-form) enclosure of one GRU step; same contract as
    :func:`interval_step`. Boxes are processed one at a time (memory ``L * H * H``).

    ``command_gens`` (``(3H, C)``, :meth:`CellWeights.command_generators`) makes the
    command box's symbols shared between coordinates (its part of ``gates_radius`` is
    then taken out of the coordinate-private error)."""
    size = cell.hidden
    out_lo = np.empty((lo.shape[0], gates_center.shape[0], size))
    out_hi = np.empty_like(out_lo)
    w_hh = cell.w_hh
    abs_w = np.abs(w_hh)
    k = size + 2
    gamma = k * max(u, _U64) / (1 - k * max(u, _U64))
    n_cmd = 0 if command_gens is None else command_gens.shape[1]
    if command_gens is not None:
        gates_radius = np.maximum(gates_radius - np.abs(command_gens).sum(1)[None], 0.0)
    for b in range(lo.shape[0]):
        center = (hi[b] + lo[b]) / 2
        radius = np.nextafter(np.maximum(hi[b] - center, center - lo[b]), np.inf)
        # Pre-activations W_hh h + b_hh: exact linear part, rounding in the error term.
        gh_center = w_hh @ center + cell.b_hh
        # Symbols 0..H-1: h_j's deviation in the box; H..H+C-1: the command's.
        gh_gens = np.concatenate([w_hh * radius[None, :], np.zeros((3 * size, n_cmd))], 1)
        gi_gens = None
        if command_gens is not None:
            gi_gens = np.concatenate([np.zeros((3 * size, size)), command_gens], 1)
        gh_err = 3 * gamma * (abs_w @ (np.abs(center) + radius) + np.abs(cell.b_hh)) + _TINY
        h_gens = np.concatenate([np.diag(radius), np.zeros((size, n_cmd))], 1)
        h_form = _Form(center, h_gens, np.zeros(size))

        pre_h = (gh_center, gh_gens, gh_err, gi_gens)
        inputs = (gates_center, gates_radius)
        r = _relax(_gate(slice(0, size), pre_h, inputs, u), _sigmoid, _sigmoid_derivative, u)
        z = _relax(_gate(slice(size, 2 * size), pre_h, inputs, u), _sigmoid,
                   _sigmoid_derivative, u)  # fmt: skip
        a_n = _gate(slice(2 * size, 3 * size), pre_h, None, u)
        prod = _times(r, a_n, u)
        n_gens = prod.gens if gi_gens is None else prod.gens + gi_gens[2 * size :][None]
        pre_center = prod.center + gates_center[:, 2 * size :]
        pre = _rounded(_Form(pre_center, n_gens, prod.err + gates_radius[:, 2 * size :]), u)
        n = _relax(pre, np.tanh, _tanh_derivative, u)
        diff = _rounded(_Form(h_form.center - n.center, h_form.gens - n.gens, n.err), u)
        moved = _times(z, diff, u)
        new = _rounded(_Form(n.center + moved.center, n.gens + moved.gens, n.err + moved.err), u)
        out_lo[b], out_hi[b] = new.bounds()
    return cell.quantize(out_lo), cell.quantize(out_hi)


def _gate(rows, pre_h, inputs, u: float) -> _Form:
    """The affine form of gate pre-activations ``rows``: the recurrent part ``pre_h`` =
    (center, gens, err, input gens), plus the letters' input part ``inputs`` =
    (center, radius) (``None``: recurrent part only, broadcast to the letters later)."""
    gh_center, gh_gens, gh_err, gi_gens = pre_h
    if inputs is None:
        return _rounded(_Form(gh_center[rows][None], gh_gens[rows][None], gh_err[rows][None]), u)
    gates_center, gates_radius = inputs
    center = gh_center[rows][None] + gates_center[:, rows]
    err = gh_err[rows][None] + gates_radius[:, rows]
    gens = gh_gens[rows] if gi_gens is None else gh_gens[rows] + gi_gens[rows]
    gens = np.broadcast_to(gens, (gates_center.shape[0], *gens.shape))
    return _rounded(_Form(center, gens, err), u)


# ------------------------------------------------------------- decoder and MLP
def decoder_margins(
    cell: CellWeights, lo: np.ndarray, hi: np.ndarray, classes: np.ndarray, u: float
) -> np.ndarray:
    """``(B,)`` lower bound over each box of ``logit[class] - max_{j != class} logit[j]``.

    Positive: the decoder's argmax is ``classes[b]`` everywhere in box ``b`` (ties
    excluded). ``classes (B,)`` int; a negative class gives ``-inf``.
    """
    center, radius = (hi + lo) / 2, (hi - lo) / 2
    radius = np.nextafter(np.maximum(radius, np.maximum(hi - center, center - lo)), np.inf)
    out = np.full(lo.shape[0], -np.inf)
    n_classes = cell.dec_w.shape[0]
    for b in range(lo.shape[0]):
        c = int(classes[b])
        if c < 0 or n_classes < 2:
            out[b] = np.inf if n_classes == 1 and c == 0 else -np.inf
            continue
        others = np.delete(np.arange(n_classes), c)
        diff_w = cell.dec_w[c][None] - cell.dec_w[others]
        diff_b = cell.dec_b[c] - cell.dec_b[others]
        # The difference of two logits, as one affine map (its rounding included).
        mid, rad = affine_bounds(diff_w, center[b][None], radius[b][None], diff_b, u)
        # Each logit is computed separately by the model: bound that rounding too.
        k = cell.dec_w.shape[1] + 2
        gamma = k * max(u, _U64) / (1 - k * max(u, _U64))
        logit_size = np.abs(cell.dec_w) @ (np.abs(center[b]) + radius[b]) + np.abs(cell.dec_b)
        extra = 2 * gamma * (logit_size[c] + logit_size[others])
        out[b] = float(np.min(mid[0] - rad[0] - extra))
    return out


def mlp_bounds(
    layers: Sequence[tuple[np.ndarray, np.ndarray]],
    features: np.ndarray,
    radius: float,
    norm: str,
    u: float,
    *,
    ball_dims: int | None = None,
    feature_slack: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Center and radius of the command MLP's output over a ball of inputs.

    Args:
        layers: ``(weight, bias)`` pairs, ReLU between them (not after the last).
        features: ``(n,)`` the nominal MLP input.
        radius: ball radius around the first ``ball_dims`` features (default: all).
        norm: ``"l2"`` or ``"linf"`` ball; the first layer's bound is exact per output
            (dual norms of the weight rows), later layers use intervals.
        u: unit roundoff of the evaluation precision.
        feature_slack: ``(n,)`` extra box radius on the features (e.g. the rounding of
            an upstream token encoder).

    Returns:
        ``(C,)`` center and radius.
    """
    if norm not in ("l2", "linf"):
        raise ValueError(f"norm must be 'l2' or 'linf', got {norm!r}")
    features = np.asarray(features, dtype=np.float64)
    dims = features.size if ball_dims is None else int(ball_dims)
    slack = np.zeros_like(features) if feature_slack is None else np.asarray(feature_slack)
    center, rad = features[None], slack[None].copy()
    if not layers:
        ball = np.zeros_like(features)
        ball[:dims] = radius
        return features, (slack + ball) * (1 + 4 * _U64)
    for k, (weight, bias) in enumerate(layers):
        if k == 0:
            # Exact per output for the ball (dual norm of the weight row), plus the box
            # of the slack, plus the rounding of everything (4 gamma: center, radius,
            # the dual norm and the model's own evaluation).
            rows = weight[:, :dims]
            dual = np.sqrt((rows**2).sum(1)) if norm == "l2" else np.abs(rows).sum(1)
            ball = np.zeros_like(features)
            ball[:dims] = radius
            abs_w = np.abs(weight)
            n_terms = weight.shape[1] + 2
            gamma = n_terms * max(u, _U64) / (1 - n_terms * max(u, _U64))
            magnitude = abs_w @ (np.abs(features) + slack + ball) + np.abs(bias)
            mid = (weight @ features + bias)[None]
            rad_out = abs_w @ slack + radius * dual + 4 * gamma * magnitude
            rad_out = (rad_out * (1 + 4 * _U64) + _TINY)[None]
        else:
            mid, rad_out = affine_bounds(weight, center, rad, bias, u)
        if k < len(layers) - 1:
            lo, hi = _to_interval(mid, rad_out)
            lo, hi = np.maximum(lo, 0.0), np.maximum(hi, 0.0)
            mid = (lo + hi) / 2
            rad_out = np.nextafter(np.maximum(hi - mid, mid - lo), np.inf)
        center, rad = mid, rad_out
    return center[0], rad[0]
