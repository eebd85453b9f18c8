"""Tests of svll.losses: Bias-DPO values by hand, DPO/cDPO special cases, gradients, edge cases."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from svll.losses import (
    DEFAULT_BETA,
    DEFAULT_CHOSEN_WEIGHT,
    DEFAULT_DPO_WEIGHT,
    DEFAULT_LABEL_SMOOTHING,
    DEFAULT_SFT_WEIGHT,
    DEFAULT_UL_THRESHOLD,
    STANDARD_DPO,
    BiasDPOLoss,
    BiasDPOOutput,
    bias_dpo_loss,
)

# Hyperparameters with w=1, a=1, b=0, tau=+inf, eps=0: Bias-DPO reduces to standard DPO.


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def _log_sigmoid(x: float) -> float:
    # Stable for large |x|, written independently of F.logsigmoid.
    return -math.log1p(math.exp(-x)) if x >= 0 else x - math.log1p(math.exp(x))


def _t(*values: float, requires_grad: bool = False) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64, requires_grad=requires_grad)


# --- hand-computed values ------------------------------------------------------------------------

# beta=0.5, w=2, a=1, b=0.5, tau=-1, eps=0.1; a batch of two:
#   example 0: pc=-1.0, pr=-0.5, rc=-2.0, rr=-1.0
#   example 1: pc=-3.0, pr=-2.0, rc=-2.5, rr=-2.5
HAND = dict(
    beta=0.5, chosen_weight=2.0, dpo_weight=1.0, sft_weight=0.5, ul_threshold=-1.0, label_smoothing=0.1
)


def _hand_inputs(requires_grad: bool = False) -> tuple[torch.Tensor, ...]:
    return (
        _t(-1.0, -3.0, requires_grad=requires_grad),  # policy chosen
        _t(-0.5, -2.0, requires_grad=requires_grad),  # policy rejected
        _t(-2.0, -2.5),  # ref chosen
        _t(-1.0, -2.5),  # ref rejected
    )


def test_hand_computed_values_for_every_field() -> None:
    out = bias_dpo_loss(*_hand_inputs(), **HAND)

    # chosen_logratio:   ex0 -1.0 - (-2.0) = 1.0      ex1 -3.0 - (-2.5) = -0.5
    # rejected_logratio: ex0 -0.5 - (-1.0) = 0.5      ex1 -2.0 - (-2.5) = 0.5
    # logits = 2*chosen - rejected: ex0 2*1.0 - 0.5 = 1.5, ex1 2*(-0.5) - 0.5 = -1.5
    assert out.logits.tolist() == pytest.approx([1.5, -1.5])
    # rewards = beta * logratio
    assert out.chosen_rewards.tolist() == pytest.approx([0.5 * 1.0, 0.5 * -0.5])
    assert out.rejected_rewards.tolist() == pytest.approx([0.5 * 0.5, 0.5 * 0.5])

    # beta*logits = +-0.75; L_DPO = -0.9 log sig(beta*logits) - 0.1 log sig(-beta*logits)
    dpo0 = -0.9 * math.log(_sigmoid(0.75)) - 0.1 * math.log(_sigmoid(-0.75))
    dpo1 = -0.9 * math.log(_sigmoid(-0.75)) - 0.1 * math.log(_sigmoid(0.75))
    # -log sig(0.75) = log(1 + e^-0.75) = 0.38687; -log sig(-0.75) = 0.75 + 0.38687 = 1.13687
    assert dpo0 == pytest.approx(0.46187, abs=1e-5)  # 0.9*0.38687 + 0.1*1.13687
    assert dpo1 == pytest.approx(1.06187, abs=1e-5)  # 0.9*1.13687 + 0.1*0.38687
    assert out.dpo_losses.tolist() == pytest.approx([dpo0, dpo1])

    # L_SFT = -pc
    assert out.sft_losses.tolist() == pytest.approx([1.0, 3.0])
    # L_UL = max(0, pr - tau): ex0 max(0, -0.5 + 1) = 0.5 (active), ex1 max(0, -2 + 1) = 0
    assert out.ul_losses.tolist() == pytest.approx([0.5, 0.0])
    assert out.ul_active.tolist() == [True, False]
    assert out.ul_active.dtype == torch.bool

    # total = a*dpo + b*sft + ul
    total0 = 1.0 * dpo0 + 0.5 * 1.0 + 0.5
    total1 = 1.0 * dpo1 + 0.5 * 3.0 + 0.0
    assert out.losses.tolist() == pytest.approx([total0, total1])
    assert out.loss.item() == pytest.approx((total0 + total1) / 2)
    assert out.loss.shape == ()
    for field in (
        "losses",
        "dpo_losses",
        "sft_losses",
        "ul_losses",
        "chosen_rewards",
        "rejected_rewards",
        "logits",
    ):
        assert getattr(out, field).shape == (2,), field


def test_hand_computed_gradients() -> None:
    pc, pr, rc, rr = _hand_inputs(requires_grad=True)
    bias_dpo_loss(pc, pr, rc, rr, **HAND).loss.backward()
    # dL_DPO/dlogits = beta * (sig(beta*logits) - (1 - eps)); dlogits/dpc = w, dlogits/dpr = -1;
    # dL_SFT/dpc = -1; dL_UL/dpr = 1 where active; the batch mean divides by B = 2.
    g0 = 0.5 * (_sigmoid(0.75) - 0.9)
    g1 = 0.5 * (_sigmoid(-0.75) - 0.9)
    assert pc.grad.tolist() == pytest.approx([(2.0 * g0 - 0.5) / 2, (2.0 * g1 - 0.5) / 2])
    assert pr.grad.tolist() == pytest.approx([(-g0 + 1.0) / 2, (-g1 + 0.0) / 2])


# --- special cases: standard DPO, conservative DPO -----------------------------------------------


def _textbook_dpo(pc: float, pr: float, rc: float, rr: float, beta: float) -> float:
    # Rafailov et al. 2023, Eq. 7: -log sig(beta * ((pc - rc) - (pr - rr)))
    return -_log_sigmoid(beta * ((pc - rc) - (pr - rr)))


def _trl_sigmoid_loss(pc, pr, rc, rr, beta: float) -> torch.Tensor:
    """trl's own DPOTrainer._compute_loss (loss_type="sigmoid", f_divergence_type="reverse_kl"), called on a model
    whose per-token log-probs sum to the given sequence log-probs and with precomputed reference log-probs: one
    example a call, so the batch mean trl returns is that example's loss. Not a copy of trl's formula: if trl's
    loss changes, this changes with it."""
    from collections import defaultdict
    from types import SimpleNamespace

    from trl import DPOTrainer

    class _Model(torch.nn.Module):
        def __init__(self, logps: torch.Tensor) -> None:
            super().__init__()
            self.logps = logps

        def forward(self, **_: object) -> SimpleNamespace:
            n = self.logps.shape[0]
            log_probs = torch.zeros(n, 3, dtype=self.logps.dtype)
            log_probs[:, 1] = self.logps  # one completion token carries the whole sequence log-prob
            return SimpleNamespace(log_probs=log_probs, entropy=torch.zeros(n, 3), mean_logits=torch.zeros(n, 3),
                                   is_top1=torch.zeros(n, 3, dtype=torch.bool))

    identity = SimpleNamespace(device=torch.device("cpu"), gather_for_metrics=lambda t: t, gather=lambda t: t)
    out = []
    for i in range(pc.shape[0]):
        model = _Model(torch.stack([pc[i], pr[i]]))
        stub = SimpleNamespace(
            model=model, accelerator=identity, aux_loss_enabled=False, ld_alpha=None, precompute_ref_logps=True,
            f_divergence_type="reverse_kl", loss_types=["sigmoid"], loss_weights=[1.0], beta=beta,
            label_smoothing=0.0, use_weighting=False, _metrics=defaultdict(lambda: defaultdict(list)),
            _total_train_tokens=0, _tp_size=1,
        )
        inputs = {"input_ids": torch.zeros(2, 4, dtype=torch.long), "attention_mask": torch.ones(2, 4, dtype=torch.long),
                  "completion_mask": torch.tensor([[0, 0, 1, 0]] * 2), "ref_chosen_logps": rc[i:i + 1],
                  "ref_rejected_logps": rr[i:i + 1]}
        out.append(DPOTrainer._compute_loss(stub, model, inputs, False))
    return torch.stack(out)


def test_standard_dpo_special_case_matches_textbook_and_trl() -> None:
    pc, pr, rc, rr = _t(-1.0, -7.5, -0.2), _t(-2.0, -1.0, -0.3), _t(-1.5, -6.0, -0.2), _t(-1.0, -2.0, -0.1)
    out = bias_dpo_loss(pc, pr, rc, rr, beta=0.3, **STANDARD_DPO)
    # ex0: (-1+1.5) - (-2+1) = 1.5 -> -log sig(0.45); ex1: (-7.5+6) - (-1+2) = -2.5; ex2: 0 - (-0.2) = 0.2
    assert out.dpo_losses[0].item() == pytest.approx(-math.log(_sigmoid(0.3 * 1.5)))
    expected = [_textbook_dpo(*row, beta=0.3) for row in zip(*(x.tolist() for x in (pc, pr, rc, rr)))]
    assert out.losses.tolist() == pytest.approx(expected, rel=1e-12)
    torch.testing.assert_close(out.losses, _trl_sigmoid_loss(pc, pr, rc, rr, 0.3))
    torch.testing.assert_close(out.losses, out.dpo_losses)
    assert not out.ul_active.any()
    assert out.ul_losses.tolist() == [0.0, 0.0, 0.0]


def test_conservative_dpo_special_case() -> None:
    # cDPO (Mitchell 2023, Eq. 3): -(1-eps) log sig(beta*h) - eps log sig(-beta*h), h the DPO margin.
    pc, pr, rc, rr = _t(-1.0, -4.0), _t(-3.0, -1.0), _t(-2.0, -4.0), _t(-2.0, -2.0)
    eps, beta = 0.2, 0.5
    out = bias_dpo_loss(pc, pr, rc, rr, beta=beta, **{**STANDARD_DPO, "label_smoothing": eps})
    h = [(-1.0 + 2.0) - (-3.0 + 2.0), (-4.0 + 4.0) - (-1.0 + 2.0)]  # [2.0, -1.0]
    expected = [-(1 - eps) * _log_sigmoid(beta * x) - eps * _log_sigmoid(-beta * x) for x in h]
    assert out.losses.tolist() == pytest.approx(expected, rel=1e-12)


def test_chosen_weight_scales_only_the_chosen_logratio() -> None:
    pc, pr, rc, rr = _t(-1.0), _t(-2.0), _t(-3.0), _t(-2.5)
    out = bias_dpo_loss(pc, pr, rc, rr, beta=0.1, **{**STANDARD_DPO, "chosen_weight": 3.0})
    # 3 * (-1 + 3) - (-2 + 2.5) = 6 - 0.5 = 5.5
    assert out.logits.item() == pytest.approx(5.5)
    assert out.dpo_losses.item() == pytest.approx(-math.log(_sigmoid(0.55)))


@settings(max_examples=200, deadline=None)
@given(
    rows=st.lists(
        st.tuples(*[st.floats(min_value=-1e4, max_value=0.0, allow_nan=False)] * 4), min_size=1, max_size=8
    ),
    beta=st.floats(min_value=1e-3, max_value=5.0),
)
def test_property_standard_dpo_is_a_special_case(rows: list[tuple[float, ...]], beta: float) -> None:
    pc, pr, rc, rr = (torch.tensor(col, dtype=torch.float64) for col in zip(*rows))
    out = bias_dpo_loss(pc, pr, rc, rr, beta=beta, **STANDARD_DPO)
    expected = [_textbook_dpo(*row, beta=beta) for row in rows]
    assert out.losses.tolist() == pytest.approx(expected, rel=1e-9, abs=1e-9)
    assert out.loss.item() == pytest.approx(sum(expected) / len(expected), rel=1e-9, abs=1e-9)
    torch.testing.assert_close(out.losses, _trl_sigmoid_loss(pc, pr, rc, rr, beta), rtol=1e-9, atol=1e-9)


# --- the unlikelihood hinge ----------------------------------------------------------------------


def test_unlikelihood_zero_below_threshold_and_linear_above() -> None:
    tau = math.log(0.5)  # -0.6931...
    pr = _t(-5.0, -0.7, tau, -0.5, -0.01, requires_grad=True)
    zeros = _t(0.0, 0.0, 0.0, 0.0, 0.0)
    out = bias_dpo_loss(zeros, pr, zeros, zeros, beta=0.1, dpo_weight=0.0, sft_weight=0.0, ul_threshold=tau)
    # below or at tau: 0 and inactive; above: pr - tau
    assert out.ul_active.tolist() == [False, False, False, True, True]
    assert out.ul_losses.tolist() == pytest.approx([0.0, 0.0, 0.0, -0.5 - tau, -0.01 - tau])
    out.loss.backward()
    assert pr.grad.tolist() == pytest.approx([0.0, 0.0, 0.0, 1 / 5, 1 / 5])


def test_unlikelihood_off_with_infinite_threshold_and_never_active_above_zero() -> None:
    pr = _t(-1e4, -1.0, 0.0)
    for tau in (math.inf, 0.0, 3.0):  # log-probs are <= 0, so tau >= 0 never fires
        out = bias_dpo_loss(pr, pr, pr, pr, ul_threshold=tau)
        assert not out.ul_active.any()
        assert out.ul_losses.tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("tau", [-math.inf, math.nan])
def test_unlikelihood_threshold_minus_inf_or_nan_is_refused(tau: float) -> None:
    x = _t(-1.0)
    with pytest.raises(ValueError, match="ul_threshold"):
        bias_dpo_loss(x, x, x, x, ul_threshold=tau)
    with pytest.raises(ValueError, match="ul_threshold"):
        BiasDPOLoss(ul_threshold=tau)


# --- gradients and detachment --------------------------------------------------------------------


def test_gradients_reach_policy_and_not_reference() -> None:
    pc, pr = _t(-1.0, -2.0, requires_grad=True), _t(-0.3, -3.0, requires_grad=True)
    rc, rr = _t(-1.2, -2.5), _t(-0.5, -2.0)
    out = bias_dpo_loss(pc, pr, rc, rr)
    out.loss.backward()
    assert pc.grad is not None and pr.grad is not None
    assert torch.all(pc.grad != 0) and torch.all(pr.grad != 0)
    assert rc.grad is None and rr.grad is None
    assert not rc.requires_grad and not rr.requires_grad


def test_reference_is_a_constant_even_when_it_carries_grad() -> None:
    pc, pr = _t(-1.0, requires_grad=True), _t(-2.0, requires_grad=True)
    rc, rr = _t(-1.5, requires_grad=True), _t(-1.0, requires_grad=True)
    bias_dpo_loss(pc, pr, rc, rr).loss.backward()
    assert rc.grad is None and rr.grad is None
    assert pc.grad is not None


def test_rewards_are_detached_and_loss_is_attached() -> None:
    pc, pr = _t(-1.0, -2.0, requires_grad=True), _t(-0.3, -3.0, requires_grad=True)
    out = bias_dpo_loss(pc, pr, _t(-1.2, -2.5), _t(-0.5, -2.0))
    for rewards in (out.chosen_rewards, out.rejected_rewards):
        assert rewards.grad_fn is None and not rewards.requires_grad
    assert out.loss.grad_fn is not None
    assert out.logits.requires_grad and out.dpo_losses.requires_grad


def test_sft_term_gradient() -> None:
    pc, pr = _t(-1.0, -2.0, -3.0, requires_grad=True), _t(-1.0, -1.0, -1.0)
    out = bias_dpo_loss(pc, pr, pr, pr, dpo_weight=0.0, sft_weight=2.0, ul_threshold=math.inf)
    out.loss.backward()
    assert out.loss.item() == pytest.approx(2.0 * (1.0 + 2.0 + 3.0) / 3)
    assert pc.grad.tolist() == pytest.approx([-2.0 / 3] * 3)


# --- numerical edge cases ------------------------------------------------------------------------

EXTREME = {
    "all -1e4": ([-1e4, -1e4], [-1e4, -1e4], [-1e4, -1e4], [-1e4, -1e4]),
    "all zero": ([0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]),
    "policy far below ref": ([-1e4, -1e4], [-1e4, 0.0], [0.0, 0.0], [0.0, -1e4]),
    "policy far above ref": ([0.0, 0.0], [0.0, -1e4], [-1e4, -1e4], [-1e4, 0.0]),
    "mixed": ([-1e4, 0.0], [0.0, -1e4], [-1e4, 0.0], [0.0, -1e4]),
}


@pytest.mark.parametrize("case", sorted(EXTREME))
@pytest.mark.parametrize(
    "hyper",
    [
        {},
        STANDARD_DPO,
        {"ul_threshold": math.inf, "label_smoothing": 0.0},
        {"ul_threshold": -1e4, "label_smoothing": 0.49, "chosen_weight": 3.0, "beta": 2.0},
        {"ul_threshold": 0.0, "sft_weight": 1.0},
    ],
    ids=["defaults", "standard", "tau_inf", "eps_0.49", "tau_0"],
)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_no_nan_or_inf_at_extreme_inputs(case: str, hyper: dict, dtype: torch.dtype) -> None:
    pc, pr, rc, rr = (torch.tensor(v, dtype=dtype) for v in EXTREME[case])
    pc.requires_grad_(True)
    pr.requires_grad_(True)
    out = bias_dpo_loss(pc, pr, rc, rr, **hyper)
    assert out.loss.dtype == dtype
    for field in ("loss", "losses", "dpo_losses", "sft_losses", "ul_losses", "logits", "chosen_rewards"):
        assert torch.isfinite(getattr(out, field)).all(), field
    out.loss.backward()
    assert torch.isfinite(pc.grad).all() and torch.isfinite(pr.grad).all()


def test_large_margin_saturates_instead_of_overflowing() -> None:
    # beta * logits = 0.1 * (1.5 * 1e4 + 1e4) = 2500: log sig(2500) ~ 0, log sig(-2500) ~ -2500.
    pc, pr = _t(0.0, -1e4, requires_grad=True), _t(-1e4, 0.0, requires_grad=True)
    rc, rr = _t(-1e4, 0.0), _t(0.0, -1e4)
    out = bias_dpo_loss(pc, pr, rc, rr, beta=0.1, chosen_weight=1.5, ul_threshold=math.inf)
    assert out.dpo_losses.tolist() == pytest.approx([0.0, 2500.0], abs=1e-9)


# --- module, defaults, validation ----------------------------------------------------------------


def test_module_and_function_agree() -> None:
    hyper = dict(
        beta=0.2, chosen_weight=1.7, dpo_weight=0.8, sft_weight=0.3, ul_threshold=-0.4, label_smoothing=0.05
    )
    inputs = (_t(-1.0, -0.2, -9.0), _t(-0.1, -4.0, -0.3), _t(-1.5, -0.2, -8.0), _t(-0.5, -3.0, -0.3))
    loss_fn = BiasDPOLoss(**hyper)
    assert isinstance(loss_fn, torch.nn.Module)
    assert list(loss_fn.parameters()) == []
    assert "chosen_weight=1.7" in repr(loss_fn)
    a, b = loss_fn(*inputs), bias_dpo_loss(*inputs, **hyper)
    assert isinstance(a, BiasDPOOutput)
    for field in BiasDPOOutput.__dataclass_fields__:
        torch.testing.assert_close(getattr(a, field), getattr(b, field), rtol=0, atol=0)


def test_defaults() -> None:
    assert DEFAULT_BETA == 0.1
    assert DEFAULT_CHOSEN_WEIGHT > 1  # the paper: w > 1
    assert DEFAULT_DPO_WEIGHT == 1.0 and DEFAULT_SFT_WEIGHT > 0
    assert DEFAULT_UL_THRESHOLD == pytest.approx(math.log(0.5))
    assert DEFAULT_LABEL_SMOOTHING == 0.0
    x = _t(-1.0, -2.0)
    torch.testing.assert_close(BiasDPOLoss()(x, x, x, x).losses, bias_dpo_loss(x, x, x, x).losses)
    # Defaults at equal policy/ref: logits 0, L_DPO = log 2; L_SFT = -pc; L_UL = 0 (pr <= log 0.5).
    out = bias_dpo_loss(x, x, x, x)
    assert out.losses.tolist() == pytest.approx([math.log(2) + 0.1 * 1.0, math.log(2) + 0.1 * 2.0])


BAD_HYPER = [
    ("beta", 0.0),
    ("beta", -0.1),
    ("beta", math.nan),
    ("beta", math.inf),
    ("label_smoothing", -0.01),
    ("label_smoothing", 0.5),
    ("label_smoothing", math.nan),
    ("chosen_weight", -1.0),
    ("dpo_weight", -0.5),
    ("sft_weight", -1e-9),
    ("sft_weight", math.inf),
    ("chosen_weight", math.nan),
    ("beta", "0.1"),
    ("sft_weight", None),
    ("dpo_weight", True),
]


@pytest.mark.parametrize(("name", "value"), BAD_HYPER, ids=[f"{n}={v!r}" for n, v in BAD_HYPER])
def test_bad_hyperparameters_raise(name: str, value: object) -> None:
    x = _t(-1.0)
    with pytest.raises(ValueError, match=name):
        bias_dpo_loss(x, x, x, x, **{name: value})
    with pytest.raises(ValueError, match=name):
        BiasDPOLoss(**{name: value})


def test_zero_weights_are_allowed() -> None:
    x = _t(-1.0)
    out = bias_dpo_loss(x, x, x, x, chosen_weight=0.0, dpo_weight=0.0, sft_weight=0.0, ul_threshold=math.inf)
    assert out.loss.item() == 0.0


@pytest.mark.parametrize(
    ("tensors", "match"),
    [
        ((_t(-1.0, -2.0), _t(-1.0), _t(-1.0, -2.0), _t(-1.0, -2.0)), "policy_rejected_logps has shape"),
        ((_t(-1.0), _t(-1.0), _t(-1.0), _t(-1.0, -2.0)), "ref_rejected_logps has shape"),
        ((torch.zeros(2, 3),) * 4, "must be 1-D"),
        ((torch.tensor(-1.0),) * 4, "must be 1-D"),
        ((torch.zeros(0),) * 4, "empty"),
        ((torch.tensor([1, 2]),) * 4, "floating-point"),
        (([-1.0], _t(-1.0), _t(-1.0), _t(-1.0)), "must be a torch.Tensor"),
    ],
    ids=["rejected-shape", "ref-shape", "2-D", "0-D", "empty", "int", "list"],
)
def test_bad_tensors_raise(tensors: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        bias_dpo_loss(*tensors)


# --- length normalisation ------------------------------------------------------------------------


def test_length_normalisation_off_by_default_changes_nothing() -> None:
    inputs = _hand_inputs()
    lengths = dict(chosen_lengths=torch.tensor([4, 2]), rejected_lengths=torch.tensor([3, 5]))
    plain = bias_dpo_loss(*inputs, **HAND)
    with_lengths = bias_dpo_loss(*inputs, **HAND, **lengths)
    for field in BiasDPOOutput.__dataclass_fields__:
        torch.testing.assert_close(getattr(plain, field), getattr(with_lengths, field), rtol=0, atol=0)
    module_out = BiasDPOLoss(**HAND)(*inputs, **lengths)
    torch.testing.assert_close(module_out.losses, plain.losses, rtol=0, atol=0)


def test_length_normalisation_on_divides_sft_and_ul_only() -> None:
    # pc=[-1,-3], pr=[-0.5,-2]; lengths chosen [4,2], rejected [1,5]; tau=-1
    inputs = _hand_inputs()
    lengths = dict(chosen_lengths=torch.tensor([4, 2]), rejected_lengths=torch.tensor([1, 5]))
    plain = bias_dpo_loss(*inputs, **HAND)
    out = bias_dpo_loss(*inputs, **HAND, **lengths, length_normalize=True)
    # L_SFT = -pc/len: [1/4, 3/2]
    assert out.sft_losses.tolist() == pytest.approx([0.25, 1.5])
    # L_UL = max(0, pr/len - tau): ex0 -0.5/1 + 1 = 0.5 (active); ex1 -2/5 + 1 = 0.6 (active, unlike
    # the summed -2 + 1 < 0)
    assert out.ul_losses.tolist() == pytest.approx([0.5, 0.6])
    assert out.ul_active.tolist() == [True, True]
    # L_DPO and the rewards keep the summed log-probs
    torch.testing.assert_close(out.dpo_losses, plain.dpo_losses, rtol=0, atol=0)
    torch.testing.assert_close(out.chosen_rewards, plain.chosen_rewards, rtol=0, atol=0)
    assert out.losses.tolist() == pytest.approx(
        [plain.dpo_losses[0].item() + 0.5 * 0.25 + 0.5, plain.dpo_losses[1].item() + 0.5 * 1.5 + 0.6]
    )
    module = BiasDPOLoss(**HAND, length_normalize=True)
    torch.testing.assert_close(module(*inputs, **lengths).losses, out.losses, rtol=0, atol=0)


@pytest.mark.parametrize(
    ("lengths", "match"),
    [
        ({}, "needs chosen_lengths"),
        ({"chosen_lengths": torch.tensor([1, 1])}, "needs rejected_lengths"),
        ({"chosen_lengths": torch.tensor([1, 0]), "rejected_lengths": torch.tensor([1, 1])}, "> 0"),
        ({"chosen_lengths": torch.tensor([1, 1]), "rejected_lengths": torch.tensor([1])}, "shape"),
        ({"chosen_lengths": [1, 1], "rejected_lengths": torch.tensor([1, 1])}, "torch.Tensor"),
    ],
    ids=["missing-chosen", "missing-rejected", "zero", "shape", "list"],
)
def test_bad_lengths_raise(lengths: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        bias_dpo_loss(*_hand_inputs(), **HAND, **lengths, length_normalize=True)
