"""Process and measurement models from casadi symbolic expressions.

casadi evaluates the model and its exact Jacobians on the host in float64, batched over rows with
``Function.map``; torch sees the model as an autograd function whose backward is casadi's
vector-Jacobian product, so gradients through the model are casadi's exact derivatives.

Only first derivatives are exact and available: the Jacobians returned by :meth:`jacobian` are
constants to autograd, and the forward cannot be differentiated twice or used under ``torch.func``
transforms (casadi is not a torch operation).

casadi is imported where a model is built or a casadi object checked, not with ``import filterkit``
(a caller who builds a model has imported it already).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from .._checks import check_floating, check_tensor
from .base import Array, MeasurementModel, ProcessModel, _constant_covariance

if TYPE_CHECKING:
    import casadi as ca

    Symbolic = ca.SX | ca.MX


def _describe(value: object) -> str:
    import casadi as ca

    if isinstance(value, (ca.SX, ca.MX, ca.DM)):
        return f"{type(value).__name__} of shape {list(value.shape)}"
    return type(value).__name__


def _check_symbol(name: str, value: object) -> int:
    """Raise unless ``value`` is a non-empty casadi symbolic column; return its length."""
    import casadi as ca

    if not isinstance(value, (ca.SX, ca.MX)):
        raise TypeError(
            f"{name}: expected a casadi SX or MX symbol such as SX.sym('x', D), got {_describe(value)}"
        )
    if not value.is_valid_input():
        raise ValueError(
            f"{name}: expected a purely symbolic column such as SX.sym('x', D), got an expression"
        )
    if not value.is_column() or value.numel() == 0:
        raise ValueError(
            f"{name}: expected a non-empty column vector such as SX.sym('x', D), got {_describe(value)}"
        )
    return value.numel()


def _check_expression_type(expression: object, state: Symbolic) -> None:
    # casadi builds a Function only from one symbolic type throughout (SX or MX)
    if not isinstance(expression, type(state)):
        kind = type(state).__name__
        raise TypeError(
            f"expression: expected a casadi {kind} like `state`, got {_describe(expression)}"
        )


def _check_function_signature(fn: object, *, process: bool) -> None:
    """Check a ready casadi Function: column inputs ``(x)`` (or ``(x, a)`` for a process), one column output.

    A process model's output is the next state, so its size must be that of ``x``.
    """
    import casadi as ca

    if not isinstance(fn, ca.Function):
        raise TypeError(f"fn: expected a casadi.Function, got {type(fn).__name__}")
    if fn.n_in() not in ((1, 2) if process else (1,)) or fn.n_out() != 1:
        want = "(x) or (x, a)" if process else "(x)"
        raise ValueError(
            f"fn: expected inputs {want} and one output, got {fn.n_in()} inputs and {fn.n_out()} outputs"
        )
    for i in range(fn.n_in()):
        rows, cols = fn.size_in(i)
        if cols != 1 or rows == 0:
            raise ValueError(
                f"fn: expected input {i} to be a non-empty column vector, got shape [{rows}, {cols}]"
            )
    rows, cols = fn.size_out(0)
    if cols != 1 or rows == 0 or (process and rows != fn.size_in(0)[0]):
        want = f"[{fn.size_in(0)[0]}, 1] (the next state)" if process else "[Dz, 1]"
        raise ValueError(
            f"fn: expected the output to be a column vector {want}, got shape [{rows}, {cols}]"
        )


def _symbolic_call(fn: ca.Function) -> tuple[list[Symbolic], Symbolic]:
    """Fresh input symbols for ``fn`` and the expression ``fn(*inputs)``; SX keeps SX functions inlined."""
    inputs = fn.sx_in() if fn.is_a("SXFunction") else fn.mx_in()
    return inputs, fn.call(inputs)[0]


class _Evaluator:
    """A casadi function ``y = g(x[, a])`` and its Jacobians, evaluated row-wise on torch tensors.

    Inputs are [N, Di] tensors; casadi's mapped functions take one column per row, so rows are
    transposed on the way in and out. Mapped functions are cached per N because building a map
    costs far more than evaluating it.
    """

    def __init__(self, inputs: list[Symbolic], expression: Symbolic) -> None:
        import casadi as ca

        try:
            self.value_fn = ca.Function("value", inputs, [expression])
        except RuntimeError as err:
            names = "`state` and `action`" if len(inputs) == 2 else "`state`"
            detail = str(err).strip().splitlines()[-1]
            raise ValueError(
                f"expression: expected a function of {names} only, got one casadi rejects: {detail}"
            ) from None
        self.jacobian_fn = ca.Function(
            "jacobian", inputs, [ca.jacobian(expression, x) for x in inputs]
        )
        self.out_dim = expression.numel()
        self._mapped: dict[int, tuple[ca.Function, ca.Function]] = {}

    def _maps(self, rows: int) -> tuple[ca.Function, ca.Function]:
        if rows not in self._mapped:
            self._mapped[rows] = (self.value_fn.map(rows), self.jacobian_fn.map(rows))
        return self._mapped[rows]

    @staticmethod
    def _columns(inputs: tuple[Tensor, ...]) -> list[Array]:
        return [x.detach().to("cpu", torch.float64).numpy().T for x in inputs]

    def value(self, inputs: tuple[Tensor, ...]) -> Tensor:
        """``g`` at rows ``inputs`` ([N, Di] each) -> [N, Do], in the dtype and device of ``inputs[0]``."""
        ref = inputs[0]
        rows = ref.shape[0]
        if rows == 0:  # casadi cannot map over zero rows
            return ref.new_zeros(0, self.out_dim)
        out = self._maps(rows)[0].call(self._columns(inputs))[0].full()  # [Do, N]
        return torch.from_numpy(out.T.copy()).to(dtype=ref.dtype, device=ref.device)

    def jacobians(self, inputs: tuple[Tensor, ...]) -> list[Tensor]:
        """``dg/dx_i`` at rows ``inputs``: one [N, Do, Di] per input, in the dtype and device of that input."""
        rows = inputs[0].shape[0]
        if rows == 0:
            return [x.new_zeros(0, self.out_dim, x.shape[-1]) for x in inputs]
        blocks = self._maps(rows)[1].call(self._columns(inputs))
        result = []
        for x, block in zip(inputs, blocks):
            # the map concatenates the rows' [Do, Di] Jacobians horizontally: [Do, N * Di]
            jac = block.full().reshape(self.out_dim, rows, x.shape[-1]).transpose(1, 0, 2)
            result.append(torch.from_numpy(jac.copy()).to(dtype=x.dtype, device=x.device))
        return result

    def symbolic(self, *inputs: Symbolic) -> Symbolic | None:
        """The expression on other SX symbols (an MX function expanded first), or None where
        it cannot be expanded."""
        fn = self.value_fn
        if not fn.is_a("SXFunction"):
            try:
                fn = fn.expand()
            except RuntimeError:
                return None
        return fn.call(list(inputs))[0]

    def numpy_function(self) -> Callable[..., Array]:
        fn = self.value_fn
        return lambda *args: (
            fn.call([np.asarray(a, dtype=float).reshape(-1) for a in args])[0].full().reshape(-1)
        )


class _CasadiCall(torch.autograd.Function):
    """``g(x[, a])`` through casadi, with backward ``grad_x = J_x^T grad_out`` (and likewise for ``a``)."""

    @staticmethod
    def forward(ctx, evaluator: _Evaluator, *inputs: Tensor) -> Tensor:  # type: ignore[override]
        ctx.evaluator = evaluator
        ctx.save_for_backward(*inputs)
        return evaluator.value(inputs)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        inputs = ctx.saved_tensors
        # Jacobians are evaluated here rather than in forward so that forward-only use pays nothing
        jacobians = ctx.evaluator.jacobians(inputs)
        grads = [
            torch.einsum("no,nod->nd", grad_out.to(jac.dtype), jac) if needed else None
            for jac, needed in zip(jacobians, ctx.needs_input_grad[1:])
        ]
        return (None, *grads)


class CasadiProcessModel(ProcessModel):
    """``x_t = f(x_{t-1}, a_t) + w``, ``w ~ N(0, Q)``, with ``f`` a casadi expression.

    ``state`` is a symbolic column [D] (``SX.sym('x', D)`` or ``MX.sym``), ``expression`` the next
    state [D] in terms of it and of ``action`` [Da] (a symbol, or None for an uncontrolled model),
    ``noise_covariance`` a constant Q [D, D]. Without an action symbol, actions passed to the
    model are ignored, as for :class:`~filterkit.models.linear.LinearProcessModel`.
    """

    def __init__(
        self,
        state: Symbolic,
        expression: Symbolic,
        *,
        action: Symbolic | None = None,
        noise_covariance: Tensor,
    ) -> None:
        dim = _check_symbol("state", state)
        action_dim = 0 if action is None else _check_symbol("action", action)
        _check_expression_type(expression, state)
        if not expression.is_column() or expression.numel() != dim:
            raise ValueError(
                f"expression: expected a column vector [{dim}, 1] (the next state), got {_describe(expression)}"
            )
        super().__init__(dim, action_dim)
        self._casadi = _Evaluator([state] if action is None else [state, action], expression)
        self.register_buffer("Q", _constant_covariance("noise_covariance", noise_covariance, dim))

    @classmethod
    def from_function(cls, fn: ca.Function, *, noise_covariance: Tensor) -> CasadiProcessModel:
        """From a casadi Function ``f(x [D]) -> [D]`` or ``f(x [D], a [Da]) -> [D]``."""
        _check_function_signature(fn, process=True)
        inputs, expression = _symbolic_call(fn)
        action = inputs[1] if len(inputs) == 2 else None
        return cls(inputs[0], expression, action=action, noise_covariance=noise_covariance)

    def _inputs(self, state: Tensor, action: Tensor | None) -> tuple[Tensor, ...]:
        check_tensor("state", state, ("N", self.state_dim))
        check_floating("state", state)
        if self.action_dim == 0:
            return (state,)
        if action is None:
            raise ValueError(
                f"action: this model has a {self.action_dim}-d control input, got None"
            )
        check_tensor("action", action, ("N", self.action_dim), sizes={"N": state.shape[0]})
        check_floating("action", action)
        return state, action

    def forward(self, state: Tensor, action: Tensor | None = None) -> Tensor:
        """Next-state mean: ``state`` [N, D], ``action`` [N, Da] or None -> [N, D]; differentiable in both."""
        return _CasadiCall.apply(self._casadi, *self._inputs(state, action))

    def noise_covariance(self, state: Tensor, action: Tensor | None = None) -> Tensor:
        """The constant Q [D, D]."""
        return self.Q

    def jacobian(self, state: Tensor, action: Tensor | None = None) -> Tensor:
        """casadi's exact d f / d x at ``state`` [N, D]: [N, D, D], a constant to autograd."""
        return self._casadi.jacobians(self._inputs(state, action))[0]

    def linearize(self, state: Tensor, action: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(f [N, D], d f / d x [N, D, D])`` with casadi's exact Jacobian (torch cannot trace casadi)."""
        # torch.func cannot trace through casadi, so the EKF takes casadi's own Jacobian.
        return self(state, action), self.jacobian(state, action)

    def symbolic(self, state: Symbolic, action: Symbolic | None = None) -> Symbolic | None:
        """The model's own expression on the symbols ``state`` (and ``action``)."""
        return (
            self._casadi.symbolic(state)
            if self.action_dim == 0
            else self._casadi.symbolic(state, action)
        )

    def numpy_function(self) -> Callable[[Array, Array | None], Array]:
        """The casadi function on numpy arrays: ``(x [D], a [Da] | None) -> [D]``."""
        call = self._casadi.numpy_function()
        action_dim = self.action_dim

        def f(x: Array, a: Array | None = None) -> Array:
            if action_dim == 0:
                return call(x)
            if a is None:
                raise ValueError(f"a: this model has a {action_dim}-d control input, got None")
            return call(x, a)

        return f


class CasadiMeasurementModel(MeasurementModel):
    """``y_t = h(x_t) + v``, ``v ~ N(0, R)``, with ``h`` a casadi expression.

    ``state`` is a symbolic column [D], ``expression`` the predicted observation [Dz] in terms of
    it, ``noise_covariance`` a constant R [Dz, Dz].
    """

    def __init__(self, state: Symbolic, expression: Symbolic, *, noise_covariance: Tensor) -> None:
        dim = _check_symbol("state", state)
        _check_expression_type(expression, state)
        if not expression.is_column() or expression.numel() == 0:
            raise ValueError(
                f"expression: expected a non-empty column vector [Dz, 1], got {_describe(expression)}"
            )
        super().__init__(dim, expression.numel())
        self._casadi = _Evaluator([state], expression)
        self.register_buffer(
            "R", _constant_covariance("noise_covariance", noise_covariance, self.obs_dim)
        )

    @classmethod
    def from_function(cls, fn: ca.Function, *, noise_covariance: Tensor) -> CasadiMeasurementModel:
        """From a casadi Function ``h(x [D]) -> [Dz]``."""
        _check_function_signature(fn, process=False)
        inputs, expression = _symbolic_call(fn)
        return cls(inputs[0], expression, noise_covariance=noise_covariance)

    def _check_state(self, state: Tensor) -> Tensor:
        check_tensor("state", state, ("N", self.state_dim))
        check_floating("state", state)
        return state

    def forward(self, state: Tensor) -> Tensor:
        """Predicted observation: ``state`` [N, D] -> [N, Dz]; differentiable."""
        return _CasadiCall.apply(self._casadi, self._check_state(state))

    def noise_covariance(self, state: Tensor) -> Tensor:
        """The constant R [Dz, Dz]."""
        return self.R

    def jacobian(self, state: Tensor) -> Tensor:
        """casadi's exact d h / d x at ``state`` [N, D]: [N, Dz, D], a constant to autograd."""
        return self._casadi.jacobians((self._check_state(state),))[0]

    def linearize(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """``(h [N, Dz], d h / d x [N, Dz, D])`` with casadi's exact Jacobian (torch cannot trace casadi)."""
        # torch.func cannot trace through casadi, so the EKF takes casadi's own Jacobian.
        return self(state), self.jacobian(state)

    def symbolic(self, state: Symbolic) -> Symbolic | None:
        """The sensor's own expression on the symbol ``state``."""
        return self._casadi.symbolic(state)

    def numpy_function(self) -> Callable[[Array], Array]:
        """The casadi function on numpy arrays: ``x [D] -> [Dz]``."""
        return self._casadi.numpy_function()
