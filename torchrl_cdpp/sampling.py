"""The Monte Carlo action set of Algorithm 1 and the critic evaluated on it.

Both the critic target (eq. 19) and the Boltzmann exploration policy (Algorithm 2) evaluate the
critic Psi on ``m + 1`` actions around a centre action ``c``::

    A_MC(s, c) = [c, c + e_1, ..., c + e_m],   e_i ~ N(0, noise_std^2 I),

every candidate clamped to the action bounds. Candidate 0 is the centre itself. This module
builds that set by broadcasting (no Python loop over samples) and evaluates a critic on it with
one call.

The critic on the candidate sets can run its hidden-to-hidden matmuls in a reduced precision
(``mc_dtype``, see :func:`critic_on_candidates`), and it avoids the elementwise passes a plain
call would make over the ``[*B, n, hidden]`` activations (see :func:`_mlp_on_candidates`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from contextlib import nullcontext

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Bounded, Composite, TensorSpec

from torchrl_cdpp._checks import MC_DTYPES, check_mc_dtype

__all__ = [
    "MC_DTYPES",
    "action_bounds",
    "critic_on_candidates",
    "monte_carlo_actions",
    "resolve_action_spec",
    "takes_mlp_fast_path",
    "with_params",
]


def with_params(module: torch.nn.Module, params: TensorDictBase | None):
    """A context in which ``module`` runs with ``params`` (its own parameters if ``None``).

    The parameters are swapped in by reference (:meth:`~tensordict.TensorDictBase.to_module`),
    so in-place updates of ``params`` (a target network's :class:`~torchrl.objectives.SoftUpdate`)
    are seen by every later call. The critic target (eq. 19) runs the loss's *target* networks
    this way, and the exploration policy (Algorithm 2) the target actor and critic.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> layer = torch.nn.Linear(2, 1)
        >>> zeros = TensorDict.from_module(layer).apply(torch.zeros_like)
        >>> with with_params(layer, zeros):
        ...     layer(torch.ones(1, 2))
        tensor([[0.]])
    """
    if params is None:
        return nullcontext()
    return params.to_module(module, preserve_module_state=False)


def action_bounds(
    action_spec: TensorSpec | None,
    action_key: NestedKey = "action",
    *,
    actor: torch.nn.Module | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Returns ``(low, high)`` of a bounded action spec.

    Args:
        action_spec: a :class:`~torchrl.data.Bounded` spec, or a
            :class:`~torchrl.data.Composite` holding one under ``action_key``.
        action_key: where the action lives in a composite spec.
        actor: with an actor, a missing ``action_spec`` is looked up on it
            (:func:`resolve_action_spec`: its ``spec``, else its ``TanhModule``).

    Raises:
        ValueError: the spec is missing, has no entry ``action_key`` or is not bounded.
            CDPP clamps every Monte Carlo candidate to the bounds, so it needs them.

    Example:
        >>> import torch
        >>> from torchrl.data import Bounded
        >>> low, high = action_bounds(Bounded(-torch.ones(2), torch.ones(2), (2,)))
        >>> low, high
        (tensor([-1., -1.]), tensor([1., 1.]))
    """
    if actor is not None:
        action_spec = resolve_action_spec(actor, action_spec, action_key)
    if action_spec is None:
        raise ValueError(
            "action_spec is required: pass a Bounded spec (or a Composite holding the action), "
            "or give the actor a bounded spec."
        )
    spec = action_spec
    if isinstance(spec, Composite):
        key = unravel_key(action_key)
        if key not in spec.keys(True, True):
            raise ValueError(
                f"action_spec is a Composite without the action key {key!r}; "
                f"its keys are {list(spec.keys(True, True))}."
            )
        spec = spec[key]
    if not isinstance(spec, Bounded):
        raise ValueError(
            f"action_spec must be bounded (torchrl.data.Bounded), got {type(spec).__name__}: "
            "CDPP clamps the Monte Carlo actions to the action bounds."
        )
    low, high = spec.space.low, spec.space.high
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        raise ValueError("action_spec must have finite bounds; got infinite low/high values.")
    return low.clone(), high.clone()


def _spec_entry(spec: TensorSpec | None, action_key: NestedKey) -> TensorSpec | None:
    """The leaf of ``spec`` for ``action_key`` (``spec`` itself if it is a leaf), else ``None``."""
    if not isinstance(spec, Composite):
        return spec
    key = unravel_key(action_key)
    if key not in spec.keys(True, True):
        return None
    return spec[key]


def resolve_action_spec(
    actor: torch.nn.Module,
    action_spec: TensorSpec | None = None,
    action_key: NestedKey = "action",
) -> TensorSpec:
    """Finds the spec that bounds the actor's actions, as DDPG-style TorchRL actors carry it.

    In this order:

    1. ``action_spec``, when given;
    2. the actor's own ``spec`` (e.g. :class:`~torchrl.modules.Actor` built with ``spec=``),
       when it has an entry for ``action_key``;
    3. the last :class:`~torchrl.modules.TanhModule` inside the actor (e.g. the
       ``TensorDictSequential(MLP actor, TanhModule)`` of TorchRL's DDPG script) whose
       ``out_keys`` include ``action_key``: its ``low`` and ``high`` (TanhModule's default,
       without a spec or bounds, is [-1, 1]).

    The spec found is checked by :func:`action_bounds`, so an unbounded one is still an error.

    Raises:
        ValueError: none of the three exists; the message names all three.

    Example:
        >>> from tensordict.nn import TensorDictModule, TensorDictSequential
        >>> from torchrl.modules import MLP, TanhModule
        >>> actor = TensorDictSequential(
        ...     TensorDictModule(MLP(out_features=2, num_cells=[8]), ["observation"], ["param"]),
        ...     TanhModule(in_keys=["param"], out_keys=["action"], low=-2.0, high=2.0),
        ... )
        >>> action_bounds(resolve_action_spec(actor))
        (tensor(-2.), tensor(2.))
    """
    if action_spec is not None:
        return action_spec
    own = _spec_entry(getattr(actor, "spec", None), action_key)
    if own is not None:
        return own
    from torchrl.modules import TanhModule

    key = unravel_key(action_key)
    tanh = None
    # modules() walks nested sequences in registration (= execution) order: keep the last writer.
    for module in actor.modules():
        if isinstance(module, TanhModule) and key in [unravel_key(k) for k in module.out_keys]:
            tanh = module
    if tanh is not None:
        # TanhModule keeps its bounds as buffers "<key>_low" / "<key>_high", key joined by "_".
        name = key if isinstance(key, str) else "_".join(key)
        low, high = getattr(tanh, f"{name}_low"), getattr(tanh, f"{name}_high")
        dtype = low.dtype if low.is_floating_point() else torch.get_default_dtype()
        low, high = low.to(dtype), high.to(dtype)
        shape = torch.broadcast_shapes(low.shape, high.shape)
        return Bounded(low.expand(shape), high.expand(shape), shape, device=low.device, dtype=dtype)
    raise ValueError(
        "action_spec is required: the action bounds were found nowhere. Either pass "
        "action_spec=env.action_spec (a Bounded spec), give the actor a bounded spec "
        "(e.g. Actor(..., spec=env.action_spec)), or end a TensorDictSequential actor with a "
        f"TanhModule writing {key!r} (its low/high, [-1, 1] by default, are used)."
    )


def monte_carlo_actions(
    centre: torch.Tensor,
    num_samples: int,
    noise_std: float | torch.Tensor,
    low: torch.Tensor,
    high: torch.Tensor,
    *,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """Builds the Monte Carlo action set ``A_MC`` of Algorithm 1.

    Args:
        centre: the centre actions ``c``, shape ``[*B, action_dim]``.
        num_samples: ``m``, the number of noisy candidates (the set has ``m + 1`` actions).
        noise_std: standard deviation of the Gaussian perturbation, independent per candidate
            and per action dimension (the paper's "sampling noise 0.1" is a standard deviation);
            a float or a 0-dim tensor (an annealed value, read without a host sync).
        low, high: action bounds, broadcastable to ``centre``; every candidate is clamped.
        noise: optional standard-normal draws of shape ``[*B, m, action_dim]`` (for tests and
            for common random numbers); drawn with :func:`torch.randn` when omitted.

    Returns:
        the candidates, shape ``[*B, m + 1, action_dim]``; index 0 is the (clamped) centre.

    Example:
        >>> import torch
        >>> c = torch.zeros(4, 2)
        >>> a = monte_carlo_actions(c, 30, 0.1, -torch.ones(2), torch.ones(2))
        >>> a.shape
        torch.Size([4, 31, 2])
        >>> bool((a[:, 0] == c).all())
        True
    """
    if noise is None:
        noise = torch.randn(
            (*centre.shape[:-1], num_samples, centre.shape[-1]),
            device=centre.device,
            dtype=centre.dtype,
        )
    centre = centre.unsqueeze(-2)
    candidates = torch.cat([centre, centre + noise * noise_std], dim=-2)
    return torch.clamp(candidates, low, high)


def _is_plain_module(critic: TensorDictModuleBase, action_key: NestedKey) -> bool:
    # A plain TensorDictModule (ValueOperator included) can be called on tensors directly, which
    # skips building a TensorDict of batch*(m+1) rows on every update.
    return (
        type(critic).forward is TensorDictModule.forward
        and isinstance(critic.in_keys, list)
        and len(critic.out_keys) == 1
        and action_key in critic.in_keys
        and not getattr(critic, "_forward_hooks", None)
        and not getattr(critic, "_forward_pre_hooks", None)
    )


def _is_mlp_on_concat(module: torch.nn.Module) -> bool:
    # TorchRL's MLP concatenates its inputs, then runs its layers in sequence; a first Linear
    # layer can then be split into a state part and an action part (see _mlp_on_candidates).
    from torchrl.modules import MLP

    return (
        isinstance(module, MLP)
        and type(module).forward is MLP.forward
        and not module._reshape_out
        and len(module) > 0
        and type(module[0]) is torch.nn.Linear
    )


def takes_mlp_fast_path(critic: TensorDictModuleBase, action_key: NestedKey = "action") -> bool:
    """Whether :func:`critic_on_candidates` runs ``critic`` through its MLP fast path.

    True for a plain :class:`~tensordict.nn.TensorDictModule` (``ValueOperator`` included)
    around TorchRL's :class:`~torchrl.modules.MLP`; only that path honours ``mc_dtype``.
    """
    action_key = unravel_key(action_key)
    return _is_plain_module(critic, action_key) and _is_mlp_on_concat(critic.module)


def _linear_2d(
    x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None
) -> torch.Tensor:
    # One GEMM on a 2-D view, the bias fused into it (addmm); F.linear on an N-D input can take
    # slower paths (measured for bfloat16 on CPU: 5-40% slower for the 3968 x 256 x 256 layer).
    out = F.linear(x.reshape(-1, x.shape[-1]), weight, bias)
    return out.view(*x.shape[:-1], weight.shape[0])


def _activation(layer: torch.nn.Module, x: torch.Tensor, inplace: bool) -> torch.Tensor:
    # The activations of the app's critics, in place on a tensor only this function owns: no
    # new [*B, n, hidden] buffer (each fresh one costs a pass of page faults on CPU).
    if inplace:
        kind = type(layer)
        if kind is torch.nn.ReLU:
            return x.relu_()
        if kind is torch.nn.Tanh:
            return x.tanh_()
        if kind is torch.nn.ELU:
            return F.elu(x, layer.alpha, inplace=True)
    return layer(x)


def _linear_about_centre(
    hidden: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, dtype: torch.dtype
) -> torch.Tensor:
    """``hidden @ weight.T + bias`` with the large matmul in ``dtype``, accurate to the spread.

    ``hidden`` is ``[*B, n, H]``: ``n`` candidates per set, row 0 of each set its reference
    (for a Monte Carlo set, the centre action). With ``h_j = h_0 + d_j``::

        z_j = (W h_0 + b) + W d_j

    The centre term is computed in the parameters' dtype on ``[*B, 1, H]`` rows (1 / n of the
    work), the deviation term as a ``dtype`` matmul on ``[*B, n, H]`` and added back in the
    parameters' dtype. Rounding to ``dtype`` then costs a relative error of about 2^-9 (bfloat16)
    of the *deviations* ``d_j`` and ``W d_j``, which are what the mechanisms act on (Psi minus its
    set mean, its spread, the soft maximum's weights), instead of 2^-9 of the activations
    themselves: for a critic with values in the hundreds and candidate spreads of 0.02-0.2 a
    plain bfloat16 layer errs by as much as the spread (tests/test_precision.py). Row 0's
    deviation is exactly 0, so ``z_0`` is the parameters'-dtype value.

    ``hidden`` is consumed: the deviations are taken in place and the result is written back
    into its buffer when the shapes allow. On CPU a mixed-dtype elementwise op first copies its
    ``dtype`` input into a new float32 buffer, and every new ``[*B, n, H]`` buffer is paid in
    page faults on first touch, so this order (in-place subtraction, one cast, the GEMM, a copy
    into the old buffer, the centre term added in place) allocates only the two half-size
    ``dtype`` buffers, where ``sub(out=)`` / ``add`` with mixed dtypes would add two float32
    temporaries. Measured (``benchmarks/profile_target.py --layer``, 1 thread, 3968 x 256 x 256 on
    the AVX512-BF16 CPU of docs/PERFORMANCE.md): 0.5 ms more than a plain bfloat16 layer,
    2.8 ms less than float32. Under torch.compile the passes fuse.
    """
    if torch.is_grad_enabled():
        raise RuntimeError(
            f"mc_dtype={dtype} runs the critic on the Monte Carlo sets under torch.no_grad() "
            "only (the critic target is not differentiated); use mc_dtype=None for a "
            "differentiable evaluation."
        )
    centre = hidden[..., :1, :].clone()
    centre_term = _linear_2d(centre, weight, bias)
    deviation = hidden.sub_(centre).to(dtype)
    term = _linear_2d(deviation, weight.to(dtype))
    out = hidden if term.shape == hidden.shape else torch.empty_like(centre_term.expand(term.shape))
    return out.copy_(term).add_(centre_term)


def _mlp_on_candidates(
    mlp, inputs, in_keys, action_key, mc_dtype: torch.dtype | None = None
) -> torch.Tensor:
    """Runs an MLP on ``cat(state, a_j)`` for the candidates without repeating the state.

    The first layer is linear: ``W [s; a_j] + b = (W_s s + b) + W_a a_j``. The state part is
    computed once per state and broadcast over the candidates, instead of concatenating ``n``
    copies of the state; the remaining layers run on all candidates. Same arithmetic as the
    plain call up to float rounding.

    Elementwise passes over the ``[*B, n, hidden]`` activations are kept to what the
    arithmetic needs: every matmul runs on a 2-D view with its bias fused (addmm), the state
    part is added into the action part's buffer, and without autograd (the critic target, the
    exploration policy) the activations of the app's critics run in place; no state or
    candidate copy is materialised.

    With ``mc_dtype`` other than the parameters' dtype, the hidden-to-hidden Linear layers (all
    but the first and the last) run their matmul in ``mc_dtype`` about each set's row 0
    (:func:`_linear_about_centre`); the first layer, the output layer, the activations and the
    returned values keep the parameters' dtype. That needs ``torch.no_grad()``.
    """
    inplace = not torch.is_grad_enabled()
    first = mlp[0]
    weight, bias = first.weight, first.bias
    sizes = [x.shape[-1] for x in inputs]
    pre_state = None
    pre_action = None
    for x, key, w in zip(inputs, in_keys, weight.split(sizes, dim=-1), strict=True):
        if unravel_key(key) == action_key:
            pre_action = _linear_2d(x, w)
        else:
            # The bias rides on the first state part's GEMM (addmm), on [*B, hidden] rows.
            part = _linear_2d(x, w, bias if pre_state is None else None)
            pre_state = part if pre_state is None else pre_state + part
    if pre_state is None:
        pre_state = bias
    if pre_state is None:
        hidden = pre_action
    elif inplace and pre_action.shape == torch.broadcast_shapes(
        pre_action.shape, pre_state.unsqueeze(-2).shape
    ):
        # In place only when the candidates' buffer already has the broadcast shape (states
        # with a larger batch than the candidates broadcast out of place).
        hidden = pre_action.add_(pre_state.unsqueeze(-2))
    else:
        hidden = pre_action + pre_state.unsqueeze(-2)
    linears = [index for index, layer in enumerate(mlp) if type(layer) is torch.nn.Linear]
    # Not mlp[1:]: slicing a Sequential rebuilds it through MLP.__init__.
    for index, layer in enumerate(mlp):
        if not index:
            continue
        if type(layer) is not torch.nn.Linear:
            hidden = _activation(layer, hidden, inplace)
        elif index != linears[-1] and mc_dtype is not None and mc_dtype != layer.weight.dtype:
            hidden = _linear_about_centre(hidden, layer.weight, layer.bias, mc_dtype)
        else:
            hidden = _linear_2d(hidden, layer.weight, layer.bias)
    return hidden


#: On a CPU, the MLP fast path runs the candidate sets in blocks whose widest activation is
#: about this large per intra-op thread (2 MiB: 2048 rows of a 256-wide float32 layer), so that
#: each block's activations are reused from cache and from the allocator between the passes over
#: them (matmul, bias, activation) instead of streaming ``2 x B x (m + 1) x hidden`` floats
#: through freshly mapped memory several times. Measured on the AVX512-BF16 CPU of
#: docs/PERFORMANCE.md, 1 thread, 256x256 critic, interleaved: batch 64, float32 18.3 -> 13.0 ms,
#: bfloat16 unchanged; batch 256, float32 55 -> 30 ms, bfloat16 41 -> 20 ms (a busy machine).
#: Per thread, so that each thread's share of a block stays the same (2 threads at batch 64: one
#: call; not measured, the machine was too busy for 2-thread timings). A GPU runs the whole set in
#: one call.
CPU_BLOCK_BYTES = 2 * 2**20


@torch.compiler.assume_constant_result
def _intra_op_threads() -> int:
    # torch.get_num_threads() is a graph break under torch.compile; read it once per trace.
    return torch.get_num_threads()


def _mlp_on_candidates_blocked(mlp, inputs, in_keys, action_key, mc_dtype) -> torch.Tensor:
    """:func:`_mlp_on_candidates`, on a CPU in blocks of whole sets (:data:`CPU_BLOCK_BYTES`).

    Whole sets per block: each keeps its row 0, the reference of ``mc_dtype``'s deviations.
    The blocks' values are the unblocked ones up to float rounding of the GEMMs.
    """
    candidates = next(
        x for x, k in zip(inputs, in_keys, strict=True) if unravel_key(k) == action_key
    )
    n = candidates.shape[-2]
    # The sets' batch shape: the candidates' and the states' batch dimensions broadcast (either
    # may be the larger, as in the unblocked call).
    batch = torch.broadcast_shapes(
        *(x.shape[:-2] if x is candidates else x.shape[:-1] for x in inputs)
    )
    num_sets = math.prod(batch)
    width = max(layer.out_features for layer in mlp if type(layer) is torch.nn.Linear)
    itemsize = mlp[0].weight.element_size()
    block_bytes = CPU_BLOCK_BYTES * max(1, _intra_op_threads())
    per_block = max(1, block_bytes // (n * width * itemsize))
    if candidates.device.type != "cpu" or num_sets <= per_block:
        return _mlp_on_candidates(mlp, inputs, in_keys, action_key, mc_dtype)
    # [S, ...] views of the states and candidates, each broadcast to the sets' batch shape.
    flat = [
        x.expand(*batch, n, x.shape[-1]).reshape(num_sets, n, x.shape[-1])
        if x is candidates
        else x.expand(*batch, x.shape[-1]).reshape(num_sets, x.shape[-1])
        for x in inputs
    ]
    blocks = [
        _mlp_on_candidates(
            mlp, [x[start : start + per_block] for x in flat], in_keys, action_key, mc_dtype
        )
        for start in range(0, num_sets, per_block)
    ]
    value = torch.cat(blocks)
    return value.view(*batch, *value.shape[1:])


def critic_on_candidates(
    critic: TensorDictModuleBase,
    states: Mapping[NestedKey, torch.Tensor] | TensorDictBase,
    candidates: torch.Tensor,
    *,
    action_key: NestedKey = "action",
    value_key: NestedKey = "state_action_value",
    mc_dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """Evaluates ``Psi(s, a_j)`` for every state and each of its candidate actions, in one call.

    Args:
        critic: a TensorDict module reading the state entries and ``action_key`` and writing
            ``value_key`` with a trailing singleton dimension.
        states: the critic's non-action inputs, each of shape ``[*B, *feature]``.
        candidates: shape ``[*B, n, action_dim]``.
        action_key, value_key: the critic's action input and value output.
        mc_dtype: ``None`` (default: the parameters' dtype throughout) or a dtype of
            :data:`MC_DTYPES` for the hidden-to-hidden matmuls of an MLP critic
            (:func:`takes_mlp_fast_path`), computed about candidate 0 of each set so that the
            error is relative to the spread within the set, not to the values (see
            :func:`_linear_about_centre`). The first and output layers, the activations and
            Psi keep the parameters' dtype. Needs ``torch.no_grad()`` when it differs from the
            parameters' dtype (a ``RuntimeError`` otherwise). Any other critic ignores it and
            runs in its own dtype.

    Returns:
        Psi, shape ``[*B, n]``.

    Example:
        >>> import torch
        >>> from torchrl.modules import MLP, ValueOperator
        >>> critic = ValueOperator(MLP(in_features=5, out_features=1, num_cells=[8]), in_keys=["observation", "action"])
        >>> psi = critic_on_candidates(critic, {"observation": torch.randn(5, 3)}, torch.randn(5, 7, 2))
        >>> psi.shape
        torch.Size([5, 7])
    """
    action_key = unravel_key(action_key)
    mc_dtype = check_mc_dtype(mc_dtype)
    n = candidates.shape[-2]

    def expand(x: torch.Tensor) -> torch.Tensor:
        batch_ndim = candidates.ndim - 2
        x = x.unsqueeze(batch_ndim)
        return x.expand(*x.shape[:batch_ndim], n, *x.shape[batch_ndim + 1 :])

    if _is_plain_module(critic, action_key):
        inputs = [
            candidates if unravel_key(key) == action_key else states[key] for key in critic.in_keys
        ]
        if _is_mlp_on_concat(critic.module) and all(x.ndim >= 1 for x in inputs):
            value = _mlp_on_candidates_blocked(
                critic.module, inputs, critic.in_keys, action_key, mc_dtype
            )
        else:
            args = [x if x is candidates else expand(x) for x in inputs]
            value = critic.module(*args)
    else:
        batch_size = candidates.shape[:-2]
        if not isinstance(states, TensorDictBase):
            states = TensorDict(dict(states), batch_size=batch_size)
        td = states.unsqueeze(len(batch_size)).expand(*batch_size, n).clone(False)
        td.set(action_key, candidates)
        value = critic(td).get(value_key)
    return value.squeeze(-1)
