"""What training does when the collapse detector fires: ``on_collapse = warn | stop | rollback``.

- ``"warn"`` (the default): the detector's ``WARNING`` line and the event in the checkpoint, nothing
  else;
- ``"stop"``: save a checkpoint and end the run (``stop_reason="collapse"``), so no steps are
  spent on a map that scores the flat baseline;
- ``"rollback"``: restore the networks and optimisers as they were before the collapse (the older
  of the last two snapshots, taken every ``rollback_every`` steps while the depth was healthy) and
  go on with the loss term the gradient monitor names (`selfsup_depth.engine.gradients`: the
  largest logit gradient among the recipe's terms but its first, the self-supervision itself)
  turned down by ``rollback_factor``. Each rollback is logged (a ``WARNING`` line) and kept in the
  collapse monitor's ``actions`` (saved in checkpoints; a resumed run applies the same factors).
  After ``max_rollbacks`` the run goes on as with ``"warn"``. The step counter, the data order and
  the learning-rate schedule are not rewound: the steps since the snapshot are spent.

A rollback keeps two snapshots of the recipe and its optimisers in memory (for M-DASS at 128x160,
about 1 GB); with ``"warn"`` and ``"stop"`` nothing is copied.
"""

from __future__ import annotations

import copy
import logging
from collections import deque
from typing import Any

__all__ = ["CollapseResponse", "term_scales_of"]

logger = logging.getLogger(__name__)


def term_scales_of(actions: list[dict[str, Any]]) -> dict[str, float]:
    """The factor on each term's weight after `actions` (the product of the rollbacks' factors).

    Examples:
        >>> term_scales_of([{"action": "rollback", "term": "mask_depth", "factor": 0.1}] * 2)
        {'mask_depth': 0.010000000000000002}
    """
    scales: dict[str, float] = {}
    for action in actions:
        if action.get("action") == "rollback" and action.get("term"):
            scales[action["term"]] = scales.get(action["term"], 1.0) * float(action["factor"])
    return scales


class CollapseResponse:
    """Carries out ``TrainerConfig.on_collapse`` for a `Trainer` (see the module docstring).

    Args:
        trainer: the trainer (its ``config``, ``recipe``, ``optimizers``, ``scalers``,
            ``collapse_monitor`` and ``grad_monitor`` are read).
    """

    def __init__(self, trainer: Any) -> None:
        self.trainer = trainer
        self.mode = trainer.config.on_collapse
        self.snapshots: deque[tuple[int, dict[str, Any]]] = deque(maxlen=2)
        self.stop_requested = False

    def _snapshot(self) -> dict[str, Any]:
        t = self.trainer
        return copy.deepcopy(
            {
                "recipe": t.recipe.state_dict(),
                "optimizers": {k: o.state_dict() for k, o in t.optimizers.items()},
                "scalers": {k: s.state_dict() for k, s in t.scalers.items()},
            }
        )

    def _restore(self, state: dict[str, Any]) -> None:
        t = self.trainer
        t.recipe.load_state_dict(state["recipe"])
        for key, optimiser in t.optimizers.items():
            optimiser.load_state_dict(state["optimizers"][key])
        for key, scaler in t.scalers.items():
            scaler.load_state_dict(state["scalers"][key])

    def start(self, context: Any) -> None:
        """At the start of a run: refuse ``"rollback"`` under torchrun; apply the saved rollbacks' factors."""
        if self.mode == "rollback" and getattr(context, "distributed", False):
            raise ValueError(
                "on_collapse: 'rollback' restores the state on one process only; got a torchrun run of "
                f"{context.world_size} processes (use 'stop' or 'warn')"
            )
        self.stop_requested = False
        self.snapshots.clear()
        self.apply_saved()

    def apply_saved(self) -> None:
        """Put the saved rollbacks' factors on the recipe (after a resume)."""
        self.trainer.recipe.term_scales = term_scales_of(self.trainer.collapse_monitor.actions)

    def named_term(self) -> str | None:
        """The term to turn down: the largest logit gradient at the last measurement, the first term excepted."""
        t = self.trainer
        weights_of = getattr(t.recipe, "total_weights", None)
        first = next(iter(weights_of("main")), None) if weights_of is not None else None
        return t.grad_monitor.leading_term(t.grad_monitor.last, exclude=(first,))

    def after_step(self, step: int, event: Any) -> None:
        """Called after every step with the detector's new event (or None) at global step `step`."""
        t = self.trainer
        if event is None:
            if self.mode == "rollback" and not t.collapse_monitor.collapsed and step % t.config.rollback_every == 0:
                self.snapshots.append((step, self._snapshot()))
            return
        if self.mode == "stop":
            t.collapse_monitor.actions.append({"step": step, "action": "stop", "kind": event.kind})
            self.stop_requested = True
        elif self.mode == "rollback":
            self._rollback(step, event)

    def _rollback(self, step: int, event: Any) -> None:
        t = self.trainer
        done = sum(a.get("action") == "rollback" for a in t.collapse_monitor.actions)
        if done >= t.config.max_rollbacks or not self.snapshots:
            why = f"{done} rollbacks done already" if self.snapshots else "no snapshot from before the collapse"
            logger.warning("on_collapse=rollback: not rolling back at step %d (%s); training goes on", step, why)
            return
        restored_step, state = self.snapshots[0]
        self._restore(state)
        self.snapshots.clear()
        self.snapshots.append((restored_step, state))
        term = self.named_term()
        action = {
            "step": step,
            "action": "rollback",
            "kind": event.kind,
            "restored_step": restored_step,
            "term": term,
            "factor": t.config.rollback_factor,
        }
        t.collapse_monitor.actions.append(action)
        t.collapse_monitor.collapsed = False
        self.apply_saved()
        scale = t.recipe.term_scales.get(term, 1.0) if term else 1.0
        logger.warning(
            "on_collapse=rollback at step %d: restored the networks and optimisers of step %d; %s",
            step,
            restored_step,
            f"the weight of {term!r} is now x{scale:.3g} of its setting (the gradient monitor's leading term)"
            if term
            else "no term turned down (the gradient monitor has not measured; set trainer.grad_monitor_every)",
        )
