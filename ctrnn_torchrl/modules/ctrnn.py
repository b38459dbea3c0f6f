"""The CTRNN of Arie et al. (2007), Sec. 2.2, as a TorchRL recurrent TensorDict module."""
from __future__ import annotations

import operator
from typing import Any, Sequence

import torch
from tensordict import TensorDictBase, unravel_key_list
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Unbounded
from torchrl.modules import recurrent_mode

from .cell import CTRNNCell

__all__ = ["CTRNNModule"]

# The cell arguments at their defaults: with ``cell=...`` any other value is an error.
_CELL_DEFAULTS = {"tau": 5.0, "learn_tau": False, "psi": 10.0}


class _DefaultContextKey:
    """``context_key``'s default: ``"ctrnn_context"``, or ``None`` when ``context_size`` is left out."""

    def __repr__(self) -> str:
        return "'ctrnn_context' (None without context_size)"


_DEFAULT_CONTEXT_KEY = _DefaultContextKey()
#: The default of in_key, out_key and recurrent_state: "not given" (given with in_keys / out_keys, an error).
_UNSET: Any = object()


class CTRNNModule(TensorDictModuleBase):
    """The CTRNN as a recurrent TensorDict module, in the manner of :class:`~torchrl.modules.GRUModule`.

    The module wraps a :class:`~ctrnn_torchrl.modules.CTRNNCell`. It reads the
    external input ``I(t)``, the state ``u(t)`` of the output and context units
    (Eqs. 9-10) and the ``"is_init"`` marker of
    :class:`~torchrl.envs.InitTracker`; it writes the output activations
    ``O(t+1)``, the context activations ``C(t+1)`` (Eq. 11) and, under
    ``"next"``, the state ``u(t+1)``. Where ``is_init`` is true, the state is
    reset to zero (activation 0.5) before the step, as at the start of every
    trial in the paper (Sec. 4). Resets are tensor ops, so the module runs under
    :func:`torch.vmap`.

    After construction the module is *not* in recurrent mode: it runs one step
    on a tensordict of any batch shape. In recurrent mode (the
    :class:`~torchrl.modules.set_recurrent_mode` context manager, or
    ``default_recurrent_mode=True``) the last batch dim of the tensordict is
    time and one call runs the whole sequence (the BPTT training path). The
    state entering the sequence is the recurrent state at its first step
    (zero if ``is_init`` is set there, or if the key is absent); a reset
    inside the sequence restarts the state at that step. Unlike
    :class:`~torchrl.modules.GRUModule`, which writes the hidden state only at
    the end of each trajectory, ``("next", recurrent_state)`` holds ``u(t+1)``
    at every step, so both modes write the same values.

    Stacked parameters of ``N`` networks (``TensorDict.from_modules(...)``,
    applied with ``params.to_module(module)``) run as an ensemble when the
    tensordict has the learner dim first: see :meth:`CTRNNCell.scan`.

    Two ways to call it:

    * **the paper's form**, all four sizes: ``CTRNNModule(1, 10, context_size=3, output_size=3,
      feedback=(1, 2))`` is the paper's net, 3 readout units
      ``[theta_hat, V, U]`` and 3 context units; only the outputs named in
      ``feedback`` are fed back.
    * **the GRU-style form**, as a :class:`~torchrl.modules.GRUModule` is made:
      ``CTRNNModule(input_size=3, hidden_size=16, in_key="observation",
      out_key="embed")``. With ``context_size`` and/or ``output_size`` left
      out, the network is a memory: ``output_size`` defaults to
      ``hidden_size`` leaky output units, ``context_size`` to 0 (and then no
      ``"ctrnn_context"`` key is written), and every output unit is fed back
      through the hidden layer (``feedback=range(output_size)``), so
      ``out_key`` holds ``hidden_size`` features carried from step to step, as
      a GRU's output.

    Differences from :class:`~torchrl.modules.GRUModule` that remain:

    * ``hidden_size`` is the width of the hidden layer of Eq. 6, not the size of
      the state: the state ``u`` is the ``output_size + context_size`` leaky
      units (the same number as a GRU's in the GRU-style form, where
      ``output_size = hidden_size`` and there is no context).
    * Every argument after ``hidden_size`` is keyword-only (a GRU's third
      positional argument, ``num_layers``, has no counterpart): there is one
      layer and no ``num_layers``, ``bias``, ``dropout``, ``bidirectional`` or
      ``python_based``. As with a GRU, ``in_key`` and ``in_keys`` (or ``out_key``
      and ``out_keys``) together are an error.
    * The state key defaults to ``"recurrent_state_ctrnn"`` (GRU:
      ``"recurrent_state"``), so a CTRNN and a GRU can share an environment;
      ``in_key`` and ``out_key`` have defaults (``"observation"``,
      ``"ctrnn_output"``) where a GRU requires them.
    * The primer's spec has shape ``(output_size + context_size,)``, a GRU's
      ``(num_layers, hidden_size)``; it has the parameters' dtype and device.
    * The outputs are sigmoid activations in ``(0, 1)``, ``0.5`` after a reset
      (a GRU's are in ``(-1, 1)``, ``0`` after a reset), and
      ``("next", recurrent_state)`` is written at every step (see above). The
      defaults are the paper's (``tau=5``, ``psi=10``); :meth:`gru_like` makes
      the memory that stands in for a GRU (``tau=2``, ``psi=4``, centred
      features, a unit-slope init, the fused BPTT).
    * ``dtype=`` is accepted beside ``device=``, and inputs must have the
      parameters' dtype (a ``TypeError`` naming the key otherwise).
    * A non-finite input is refused (``ValueError`` naming the key and batch
      index; under :func:`torch.compile` an in-graph assertion, a
      ``RuntimeError`` naming the key, with no graph break).

    Args:
        input_size: number of external inputs (the paper: 1, the angle).
        hidden_size: hidden units (paper: 10).
        context_size: context units (paper: 3; 0 for a no-context ablation).
            Defaults to 0.
        output_size: output units (paper: 3, ``[theta_hat, V, U]``). Defaults
            to ``hidden_size``.

    Keyword Args:
        tau: time constant(s) of the output and context units (default 5).
        learn_tau: learn ``tau`` (kept positive through ``log tau``).
        psi: output gain of Eq. 9 (default 10).
        feedback: output units fed back as inputs (paper: ``(1, 2)``, V and U).
            Defaults to none in the paper's form (all four sizes given), to
            every output unit in the GRU-style form.
        in_key: the input key. Defaults to ``"observation"``.
        out_key: the key of the output activations ``O(t+1)``, shape
            ``batch + (output_size,)``. Defaults to ``"ctrnn_output"``.
        context_key: the key of the context activations ``C(t+1)``, shape
            ``batch + (context_size,)``; ``None`` to not write them. Defaults to
            ``"ctrnn_context"``, or ``None`` when ``context_size`` is left out.
        recurrent_state: the key of the state ``u``, shape
            ``batch + (output_size + context_size,)``, read at the root and
            written under ``"next"``. Defaults to ``"recurrent_state_ctrnn"``.
        in_keys: ``[input, recurrent_state]`` (``"is_init"`` is appended),
            instead of ``in_key`` and ``recurrent_state``.
        out_keys: ``[output, ("next", recurrent_state)]`` or
            ``[output, context, ("next", recurrent_state)]``, instead of
            ``out_key``, ``context_key`` and ``recurrent_state``.
        default_recurrent_mode: the recurrent mode when
            :class:`~torchrl.modules.set_recurrent_mode` does not set one.
            Defaults to ``False``.
        cell: a :class:`CTRNNCell` to wrap, instead of the size and cell
            arguments above.
        fused: in recurrent mode, run the sequence with the hand-written BPTT
            (:meth:`CTRNNCell.scan_states` with ``fused=True``: the native
            kernels where they are built). The same values, many times faster to
            differentiate over long sequences, but first-order only and not
            under :func:`torch.vmap`. Defaults to ``False``.
        centred: write ``O(t+1) - 0.5`` to ``out_key`` (in ``(-0.5, 0.5)``,
            ``0`` after a reset, as a GRU's output), for a memory whose
            features feed a head; the fed-back outputs and the state are
            unchanged. Defaults to ``False`` (the paper's activations).
        device: where the parameters are made (and the primer's spec lies).
            Defaults to torch's default device.
        dtype: the parameters' (and the primer's and inputs') floating dtype.
            Defaults to torch's default dtype.

    Attributes:
        cell: the wrapped :class:`CTRNNCell`.
        recurrent_mode: whether the module runs sequences (read-only).

    Methods:
        make_tensordict_primer: the :class:`~torchrl.envs.TensorDictPrimer`
            that makes an environment carry the recurrent state.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule as Mod, TensorDictSequential as Seq
        >>> from torchrl.modules import set_recurrent_mode
        >>> from ctrnn_torchrl.envs import make_swingup_env
        >>> from ctrnn_torchrl.modules import CTRNNModule
        >>> _ = torch.manual_seed(0)
        >>> ctrnn = CTRNNModule(1, 10, context_size=3, output_size=3, feedback=(1, 2))  # the paper's net
        >>> ctrnn.in_keys, ctrnn.out_keys
        (['observation', 'recurrent_state_ctrnn', 'is_init'],
         ['ctrnn_output', 'ctrnn_context', ('next', 'recurrent_state_ctrnn')])
        >>> # one step on a batch of 4, all starting a trial
        >>> td = TensorDict({"observation": torch.rand(4, 1), "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
        >>> td = ctrnn(td)
        >>> td["ctrnn_output"].shape, td["ctrnn_context"].shape, td["next", "recurrent_state_ctrnn"].shape
        (torch.Size([4, 3]), torch.Size([4, 3]), torch.Size([4, 6]))
        >>> # a policy: the U output mapped to the torque range [-2, 2] N m
        >>> policy = Seq(ctrnn, Mod(lambda o: 4 * o[..., 2:3] - 2, in_keys=["ctrnn_output"], out_keys=["action"]))
        >>> env = make_swingup_env().append_transform(ctrnn.make_tensordict_primer())
        >>> trial = env.rollout(120, policy)  # the primer carries the state from step to step
        >>> trial["ctrnn_context"].shape, trial["recurrent_state_ctrnn"][0].abs().max().item()
        (torch.Size([120, 3]), 0.0)
        >>> # recurrent mode, the training path: the whole trial in one call, then BPTT
        >>> with set_recurrent_mode(True):
        ...     replay = ctrnn(trial.exclude("ctrnn_output").clone())
        >>> torch.allclose(replay["ctrnn_output"], trial["ctrnn_output"], atol=1e-6)
        True
        >>> replay["ctrnn_output"].sum().backward()
        >>> ctrnn.cell.w_rec.grad.shape
        torch.Size([5, 10])
        >>> # the GRU-style form: 16 leaky units carried from step to step, all fed back
        >>> memory = CTRNNModule(input_size=1, hidden_size=16, in_key="observation", out_key="embed")
        >>> memory.in_keys, memory.out_keys, memory.cell.feedback == tuple(range(16))
        (['observation', 'recurrent_state_ctrnn', 'is_init'], ['embed', ('next', 'recurrent_state_ctrnn')], True)
        >>> memory(td.select("observation", "is_init"))["embed"].shape
        torch.Size([4, 16])
    """

    def __init__(
        self,
        input_size: int | None = None,
        hidden_size: int | None = None,
        *,
        context_size: int | None = None,
        output_size: int | None = None,
        tau: float | Sequence[float] | torch.Tensor = 5.0,
        learn_tau: bool = False,
        psi: float = 10.0,
        feedback: Sequence[int] | None = None,
        in_key: NestedKey = _UNSET,  # type: ignore[assignment]
        out_key: NestedKey = _UNSET,  # type: ignore[assignment]
        context_key: NestedKey | None = _DEFAULT_CONTEXT_KEY,
        recurrent_state: NestedKey = _UNSET,  # type: ignore[assignment]
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        default_recurrent_mode: bool | None = None,
        cell: CTRNNCell | None = None,
        fused: bool = False,
        centred: bool = False,
        device: torch.device | str | int | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        context_key_given = context_key is not _DEFAULT_CONTEXT_KEY
        if cell is None:
            if not context_key_given:
                context_key = None if context_size is None else "ctrnn_context"
            paper_form = context_size is not None and output_size is not None  # all four sizes given
            if context_size is None:
                context_size = 0
            if output_size is None:
                output_size = hidden_size
            if feedback is None:  # the GRU-style memory feeds every output back; the paper's readouts none
                feedback = () if paper_form or not isinstance(output_size, int) else range(output_size)
            cell = CTRNNCell(
                input_size, hidden_size, context_size, output_size,
                tau=tau, learn_tau=learn_tau, psi=psi, feedback=_check_feedback(feedback), device=device, dtype=dtype,
            )
        else:
            if not isinstance(cell, CTRNNCell):
                raise TypeError(f"cell must be a CTRNNCell, got {type(cell).__name__}.")
            if not context_key_given:
                context_key = "ctrnn_context"
            given = [name for name, value in (("input_size", input_size), ("hidden_size", hidden_size),
                                              ("context_size", context_size), ("output_size", output_size),
                                              ("feedback", feedback), ("device", device), ("dtype", dtype))
                     if value is not None]
            cell_kwargs = {"tau": tau, "learn_tau": learn_tau, "psi": psi}
            given += [name for name, value in cell_kwargs.items()
                      if not (isinstance(value, (bool, int, float)) and value == _CELL_DEFAULTS[name])]
            if given:
                raise ValueError(f"A CTRNNCell instance cannot be passed along with {', '.join(given)}.")
        if in_keys is not None and (in_key is not _UNSET or recurrent_state is not _UNSET):
            raise ValueError("Pass either in_keys or in_key/recurrent_state, not both.")
        if out_keys is not None and (out_key is not _UNSET or context_key_given or recurrent_state is not _UNSET):
            raise ValueError("Pass either out_keys or out_key/context_key/recurrent_state, not both.")
        in_key = "observation" if in_key is _UNSET else in_key
        out_key = "ctrnn_output" if out_key is _UNSET else out_key
        recurrent_state = "recurrent_state_ctrnn" if recurrent_state is _UNSET else recurrent_state
        for name, key in (("in_key", in_key), ("out_key", out_key), ("recurrent_state", recurrent_state)):
            _check_key(name, key)
        if context_key is not None:
            _check_key("context_key", context_key)
        if in_keys is None:
            in_keys = [in_key, recurrent_state]
        if out_keys is None:
            out_keys = [out_key, ("next", recurrent_state)]
            if context_key is not None:
                out_keys.insert(1, context_key)
        in_keys = unravel_key_list(list(in_keys))
        out_keys = unravel_key_list(list(out_keys))
        if len(in_keys) == 2:
            in_keys = in_keys + ["is_init"]
        if len(in_keys) != 3 or in_keys[-1] != "is_init":
            raise ValueError(
                "CTRNNModule expects in_keys [input, recurrent_state] (and optionally a last 'is_init'), "
                f"got {in_keys}."
            )
        if len(out_keys) not in (2, 3):
            raise ValueError(
                "CTRNNModule expects out_keys [output, ('next', recurrent_state)] or "
                f"[output, context, ('next', recurrent_state)], got {out_keys}."
            )
        self.cell = cell
        self.in_keys = in_keys
        self.out_keys = out_keys
        self._recurrent_mode = default_recurrent_mode
        self.fused = bool(fused)
        self.centred = bool(centred)

    @classmethod
    def gru_like(cls, input_size: int, hidden_size: int, **kwargs) -> "CTRNNModule":
        """A memory where a :class:`~torchrl.modules.GRUModule` would stand: the settings the agents use.

        ``hidden_size`` leaky units, all fed back, no context units (``context_size``: that many more, in the
        state, not in the features); ``tau=2``, ``psi=4``, features centred
        (``(-0.5, 0.5)``, 0 after a reset, as a GRU's), weights drawn at unit slope
        (:func:`~ctrnn_torchrl.modules.cores.init_ctrnn` with gain 4) and the fused BPTT; ``kwargs``
        (``in_key``, ``out_key``, ``recurrent_state``, ``tau``, ...) change any of them. The paper's
        defaults stay those of the constructor.

        Examples:
            >>> memory = CTRNNModule.gru_like(3, 16, in_key="observation", out_key="embed")
            >>> memory.centred, memory.fused, float(memory.cell.psi[0]), memory.out_keys[0]
            (True, True, 4.0, 'embed')
        """
        from .cores import init_ctrnn

        gain = kwargs.pop("init_gain", 4.0)
        context = kwargs.pop("context_size", 0)
        options = {"tau": 2.0, "psi": 4.0, "centred": True, "fused": True, "context_key": None, **kwargs}
        module = cls(input_size, hidden_size, context_size=context, output_size=hidden_size,
                     feedback=range(hidden_size), **options)
        if gain:
            init_ctrnn(module.cell, gain)
        return module

    def make_tensordict_primer(self):
        """Makes the :class:`~torchrl.envs.TensorDictPrimer` of the recurrent state.

        The primer adds the state key (zeros of shape ``(state_size,)``,
        expanded to the environment's batch size) to the environment's specs
        and resets it to zero at every reset, so that :meth:`~torchrl.envs.EnvBase.step_mdp`
        carries ``("next", state)`` to the root from step to step in a
        :class:`~torchrl.envs.TransformedEnv` rollout or a
        :class:`~torchrl.collectors.Collector`.

        Examples:
            >>> from ctrnn_torchrl.modules import CTRNNModule
            >>> ctrnn = CTRNNModule(1, 10, context_size=3, output_size=3, feedback=(1, 2))
            >>> primer = ctrnn.make_tensordict_primer()
            >>> primer.primers["recurrent_state_ctrnn"].shape
            torch.Size([6])
        """
        from torchrl.envs import TensorDictPrimer

        def make_tuple(key):
            return key if isinstance(key, tuple) else (key,)

        state_key = make_tuple(self.in_keys[1])
        if make_tuple(self.out_keys[-1]) != ("next", *state_key):
            raise RuntimeError(
                "make_tensordict_primer is supposed to work with in_keys/out_keys that "
                "have compatible names, ie. the out_keys should be named after ('next', <in_key>). Got "
                f"in_keys={self.in_keys} and out_keys={self.out_keys} instead."
            )
        return TensorDictPrimer(
            {state_key: Unbounded(shape=(self.cell.state_size,), dtype=self.cell.w_in.dtype, device=self.cell.w_in.device)},
            expand_specs=True,
        )

    @property
    def recurrent_mode(self) -> bool:
        """Whether the module runs whole sequences (set by :class:`~torchrl.modules.set_recurrent_mode`)."""
        rm = recurrent_mode()
        if rm is None:
            return bool(self._recurrent_mode)
        return rm

    @recurrent_mode.setter
    def recurrent_mode(self, value):
        raise RuntimeError(
            "recurrent_mode cannot be changed in-place. Please use the set_recurrent_mode context manager."
        )

    def set_recurrent_mode(self, mode: bool = True):
        """Removed, as in :class:`~torchrl.modules.GRUModule` (TorchRL >= 0.8): raises ``RuntimeError``."""
        raise RuntimeError(
            "The ctrnn.set_recurrent_mode() API has been removed, as GRUModule's in TorchRL v0.8. "
            "To set the recurrent mode, use the :class:`~torchrl.modules.set_recurrent_mode` context manager or "
            "the `default_recurrent_mode` keyword argument in the constructor."
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """One step (any batch shape), or in recurrent mode the sequences on the last batch dim."""
        in_key, state_key, init_key = self.in_keys
        cell = self.cell
        seq = self.recurrent_mode
        if seq and tensordict.ndim == 0:
            raise ValueError(
                "CTRNNModule(recurrent_mode=True) requires the input tensordict to have at least "
                "one batch dim (time). Got a 0-d tensordict."
            )
        batch = tensordict.shape
        dtype = cell.w_in.dtype
        x = _get(tensordict, in_key, batch + (cell.input_size,), dtype)
        _check_finite(x, in_key)
        is_init = _get(tensordict, init_key, batch + (1,), torch.bool)
        u = _get(tensordict, state_key, batch + (cell.state_size,), dtype, required=False)
        if seq:
            # The state entering the sequence is the one at its first step.
            u0 = x.new_zeros(batch[:-1] + (cell.state_size,)) if u is None else u[..., 0, :]
            states = cell.scan_states(x, u0, is_init, fused=self.fused)
        else:
            u0 = x.new_zeros(batch + (cell.state_size,)) if u is None else u
            states = cell.scan_states(x.unsqueeze(-2), u0, is_init.unsqueeze(-2)).squeeze(-2)
        act = torch.sigmoid(states)  # Eq. 11
        out = act[..., : cell.output_size]
        tensordict.set(self.out_keys[0], out - 0.5 if self.centred else out)
        if len(self.out_keys) == 3:
            tensordict.set(self.out_keys[1], act[..., cell.output_size :])
        tensordict.set(self.out_keys[-1], states)
        return tensordict


def _check_key(name: str, key) -> None:
    """A tensordict key: a str or a non-empty tuple of str (``ValueError`` naming the argument)."""
    if not (isinstance(key, str) or (isinstance(key, tuple) and key and all(isinstance(k, str) for k in key))):
        raise ValueError(f"{name} must be a tensordict key (a str or a tuple of str), got {key!r}.")


def _check_feedback(feedback) -> tuple[int, ...]:
    """``feedback`` as a tuple of ints (``ValueError`` naming it otherwise; its range is the cell's check)."""
    try:
        values = tuple(feedback)
    except TypeError:
        raise ValueError(f"feedback must be a sequence of output indices, got {feedback!r}.") from None
    try:
        if any(isinstance(i, bool) for i in values):
            raise TypeError
        return tuple(operator.index(i) for i in values)
    except TypeError:
        raise ValueError(f"feedback must be a sequence of output indices (ints), got {feedback!r}.") from None


def _check_finite(x: torch.Tensor, key: NestedKey) -> None:
    """The NaN guard: a non-finite input would spread through the recurrent state for the rest of the sequence.

    Eagerly a ``ValueError`` naming the key and the first bad batch index. Under
    :func:`torch.compile` an in-graph assertion (``torch._assert_async``, a
    ``RuntimeError`` naming the key) instead of a data-dependent branch, so the
    guard breaks no graph. Skipped under :func:`torch.vmap`, where the check
    would have to read the batched values.
    """
    message = (f"CTRNNModule got a non-finite {key!r}: a NaN or inf input would spread through the recurrent "
               f"state for the rest of the sequence.")
    if torch.compiler.is_compiling():
        torch._assert_async(torch.isfinite(x).all(), message)
        return
    if torch._C._functorch.is_functorch_wrapped_tensor(x) or bool(torch.isfinite(x).all()):
        return
    bad = torch.nonzero(~torch.isfinite(x).all(-1))[0].tolist()
    raise ValueError(message.replace(f"{key!r}:", f"{key!r} at batch index {tuple(bad)}:"))


def _get(
    tensordict: TensorDictBase, key: NestedKey, shape: torch.Size, dtype: torch.dtype, required: bool = True
) -> torch.Tensor | None:
    """``tensordict[key]``, checked against the expected shape and dtype (``None`` if absent and not required)."""
    value = tensordict.get(key, None)
    if value is None:
        if required:
            raise KeyError(
                f"CTRNNModule expects the key {key!r} of shape batch + {tuple(shape[-1:])} = {tuple(shape)}; "
                f"it is missing from the tensordict (keys: {list(tensordict.keys(True, True))})."
            )
        return None
    if value.shape != shape:
        raise ValueError(
            f"CTRNNModule expects {key!r} of shape batch + {tuple(shape[-1:])} = {tuple(shape)}, "
            f"got {tuple(value.shape)}."
        )
    if value.dtype != dtype:
        raise TypeError(f"CTRNNModule expects {key!r} of dtype {dtype}, got {value.dtype}.")
    return value
