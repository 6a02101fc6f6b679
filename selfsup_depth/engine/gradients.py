r"""The loss-term gradient monitor: what each named loss term pushes the depth network's output to do.

A recipe's total is a weighted sum of named terms (photometric, smoothness, M-DASS' Eq. 2, ...).
Which of them is in charge of the depth is not the one with the largest value but the one whose
*gradient* on the depth network's output is largest. Every ``every`` steps the monitor takes, for
each weighted term \(w_i L_i\) of a phase that trains depth, the gradient on every disparity map the
depth network produced in that step's forward pass (all scales; with M-DASS' joint batch the
unmasked target, the masked target and the sources), with ``torch.autograd.grad`` on the loss graph
alone (the networks are not back-propagated through), and logs three numbers per term:

- ``grad/TERM``: the L2 norm of \(\partial (w_i L_i) / \partial d\) over every disparity pixel
  \(d\) (the network's sigmoid output);
- ``grad_logit/TERM``: the same on the pre-sigmoid logit \(x\), \(\partial / \partial x =
  \partial / \partial d \cdot d(1 - d)\) (exact for sigmoid heads). Where the sigmoid saturates
  this goes to 0 while ``grad/`` does not: the term still asks, but nothing reaches the network;
- ``level/TERM``: the cosine between the term's descent direction on the disparity
  \(-\partial (w_i L_i) / \partial d\) and the uniform direction (every pixel nearer): +1 means
  the term only pushes the whole map nearer, -1 only farther, about 0 that it shapes the map
  without moving its level. A term with a large ``grad/`` and a ``level/`` near 0 shapes the
  depth; one whose ``level/`` stays near ±1 drives the map towards a depth bound.

The values go to ``log.csv`` and TensorBoard as ``PHASE/grad/TERM`` etc. (the mean over the
measured steps of the log interval), and the trainer can show the term with the largest gradient in
its progress bar (``TrainerConfig.grad_monitor_in_progress``). The training guide's section
'Which loss term is in charge' reads the table on a collapsing run and on a learning one.

Examples:
    >>> import torch
    >>> from torch import nn
    >>> net = nn.Sequential(nn.Conv2d(3, 1, 1), nn.Sigmoid())
    >>> monitor = LossGradientMonitor(every=1)
    >>> with monitor.capture(net, lambda out: [out]) as outputs:
    ...     disp = net(torch.rand(2, 3, 4, 4))
    >>> terms = {"near": -disp.mean(), "smooth": (disp[..., 1:] - disp[..., :-1]).abs().mean()}
    >>> stats = monitor.measure(terms, {"near": 1.0, "smooth": 0.5}, outputs)
    >>> round(stats["level/near"], 3), stats["grad/near"] > 0
    (1.0, True)
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import torch
from torch import nn

__all__ = ["LossGradientMonitor", "disparity_outputs", "term_gradient_stats"]


def disparity_outputs(output: Any) -> list[torch.Tensor]:
    """The disparity maps in a depth network's output: a dict's ``"disp*"`` tensors, or a tensor itself."""
    if isinstance(output, torch.Tensor):
        return [output]
    if isinstance(output, Mapping):
        return [v for k, v in output.items() if str(k).startswith("disp") and isinstance(v, torch.Tensor)]
    return []


def term_gradient_stats(gradients: list[torch.Tensor | None], outputs: list[torch.Tensor]) -> dict[str, float]:
    """``{"grad", "grad_logit", "level"}`` of one term's gradients on the sigmoid disparity `outputs`.

    Args:
        gradients: one gradient (or None: the term does not reach that output) per output.
        outputs: the disparity tensors (sigmoid outputs in (0, 1)) the gradients are taken on.
    """
    squared = logit_squared = total = 0.0
    count = 0
    for grad, disp in zip(gradients, outputs, strict=True):
        count += disp.numel()
        if grad is None:
            continue
        g = grad.detach().double()
        d = disp.detach().double()
        squared += float((g * g).sum())
        logit = g * d * (1 - d)
        logit_squared += float((logit * logit).sum())
        total += float(g.sum())
    norm = squared**0.5
    level = -total / (norm * count**0.5) if norm > 0 and count else 0.0
    return {"grad": norm, "grad_logit": logit_squared**0.5, "level": level}


class LossGradientMonitor:
    """Measures each weighted loss term's gradient on the depth network's disparity output.

    Args:
        every: measure on the steps whose number (1-based) is a multiple of this; 0 turns it off.
    """

    def __init__(self, every: int = 10) -> None:
        if not isinstance(every, int) or isinstance(every, bool) or every < 0:
            raise ValueError(f"every: expected an int >= 0 (0: off), got {every!r}")
        self.every = every
        self.last: dict[str, float] = {}

    def due(self, step: int) -> bool:
        """Whether the monitor measures at global step `step` (1-based)."""
        return self.every > 0 and step % self.every == 0

    @contextlib.contextmanager
    def capture(
        self, network: nn.Module, select: Callable[[Any], list[torch.Tensor]] = disparity_outputs
    ) -> Iterator[list[torch.Tensor]]:
        """Collect the disparity tensors `network` outputs inside the block (those that need a gradient)."""
        captured: list[torch.Tensor] = []

        def hook(module: nn.Module, args: Any, output: Any) -> None:
            captured.extend(t for t in select(output) if t.requires_grad)

        handle = network.register_forward_hook(hook)
        try:
            yield captured
        finally:
            handle.remove()

    @contextlib.contextmanager
    def watch(self, recipe: nn.Module, step: int, active: bool = True) -> Iterator[list[torch.Tensor]]:
        """`capture` on the recipe's ``networks["depth"]`` when the monitor is due at `step` (and
        `active`: rank 0 only); otherwise the block runs untouched and gets an empty list."""
        networks = getattr(recipe, "networks", None)
        network = networks["depth"] if isinstance(networks, nn.ModuleDict) and "depth" in networks else None
        if network is None or not active or not self.due(step):
            yield []
            return
        with self.capture(network) as captured:
            yield captured

    def measure(
        self, terms: Mapping[str, torch.Tensor], weights: Mapping[str, float], outputs: list[torch.Tensor]
    ) -> dict[str, float]:
        """``{"grad/TERM", "grad_logit/TERM", "level/TERM"}`` of every weighted term that reaches `outputs`.

        Terms with weight 0, without a gradient, or not reaching any output are left out. The graph
        is kept (``retain_graph``) so the training step's backward pass runs afterwards.
        """
        stats: dict[str, float] = {}
        if not outputs:
            self.last = stats
            return stats
        for name, weight in weights.items():
            term = terms.get(name)
            if not weight or not isinstance(term, torch.Tensor) or not term.requires_grad:
                continue
            gradients = torch.autograd.grad(weight * term.sum(), outputs, retain_graph=True, allow_unused=True)
            if all(g is None for g in gradients):
                continue
            for key, value in term_gradient_stats(list(gradients), outputs).items():
                stats[f"{key}/{name}"] = value
        self.last = stats
        return stats

    def measure_phase(
        self, recipe: Any, phase: str, terms: Mapping[str, torch.Tensor], outputs: list[torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        """`measure` with the recipe's weights of `phase` (``total_weights``, add-ons included; a
        recipe without it: ``loss_weights``; neither: nothing is measured), as 0-d tensors for the log."""
        weights_of = getattr(recipe, "total_weights", None) or getattr(recipe, "loss_weights", None)
        stats = self.measure(terms, weights_of(phase), outputs) if weights_of is not None else {}
        return {key: torch.tensor(value) for key, value in stats.items()}

    @staticmethod
    def leading_term(stats: Mapping[str, float], exclude: Sequence[str | None] = ()) -> str | None:
        """The term with the largest ``grad_logit`` (what reaches the network), leaving out `exclude`; or None."""
        norms = {
            k.split("/", 1)[1]: v
            for k, v in stats.items()
            if k.startswith("grad_logit/") and k.split("/", 1)[1] not in exclude
        }
        return max(norms, key=lambda k: norms[k]) if norms else None
