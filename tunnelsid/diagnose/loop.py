"""The diagnosis loop: add the missing effects one at a time while they pay.

``improve(data, model)`` diagnoses the model, adds the best-ranked significant suggestion
that lowers the validation error, and repeats until no suggestion does or ``max_steps``
are taken. The validation error is the rms error at the confirmation points when there are
any (the data's own or ``confirm``), else the leave-one-out (PRESS) rms: an effect that fits
the points but not the points left out is the start of overfitting, and a database must
predict, not recite. Every step is a version in the model's history.

Choosing by the confirmation error spends some of the confirmation set's independence: the
confirmation rms of the final model is then slightly optimistic (``steps`` and
``Improvement.to_json()["validation"]`` say which error chose).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from ..errors import BadInput
from ..model.linear import Model
from .core import Diagnosis, Suggestion, as_model, diagnose


@dataclass
class Improvement:
    """The result of :func:`improve`: the final model, its diagnosis and the steps taken."""

    model: Model
    diagnosis: Diagnosis
    steps: list[dict[str, Any]] = field(default_factory=list)
    stopped: str = ""
    validation: str = "press"

    def to_json(self) -> dict[str, Any]:
        return {
            "validation": self.validation,
            "steps": list(self.steps),
            "stopped": self.stopped,
            "model": self.model.to_json(),
            "diagnosis": self.diagnosis.to_json(),
        }

    def summary(self) -> str:
        lines = [f"Improvement of {self.model.response} ({self.validation} validation error):"]
        for s in self.steps:
            lines.append(
                f"  step {s['step']}: + {s['id']} {s['effect']} [{', '.join(s['terms'])}]"
                f"  validation rms {s['before']:.4g} -> {s['after']:.4g}  p {s['p_value']:.2g}"
            )
        lines.append(f"  stopped: {self.stopped}")
        return "\n".join(lines)


def validation_error(diagnosis: Diagnosis) -> tuple[str, float]:
    """(kind, value) of the diagnosed model's validation error: ``confirmation`` rms at the
    held-out points when there are any, else ``press`` (sqrt(PRESS / N))."""
    c = diagnosis.confirmation
    if c and c.get("n") and c.get("rms") is not None:
        return "confirmation", float(c["rms"])
    m = diagnosis.model
    return "press", math.sqrt(m.press / m.n_points) if m.press else math.inf


def next_effect(diagnosis: Diagnosis) -> tuple[Suggestion | None, float]:
    """The best-ranked significant suggestion that lowers the validation error, and the
    validation error after it (None, current when there is none)."""
    kind, current = validation_error(diagnosis)
    for s in diagnosis.suggestions:
        after = s.confirmation_rms_after if kind == "confirmation" else s.validation_rms_after
        if s.significant and after is not None and after < current:
            return s, float(after)
    return None, current


def improve(
    data: Any,
    model: Any,
    *,
    confirm: Any = None,
    max_steps: int = 4,
    level: float = 0.01,
    **options: Any,
) -> Improvement:
    """Add the best significant suggestion while the validation error falls (see the module
    doc); ``options`` go to :func:`tunnelsid.diagnose.diagnose` (``exclude``, ``knots``...).
    ``model.history`` of the result holds every version; ``steps`` what each added."""
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 0:
        raise BadInput(f"improve: max_steps {max_steps!r}: expected an integer >= 0")
    model = as_model(model)
    d = diagnose(data, model, level=level, confirm=confirm, **options)
    kind, _ = validation_error(d)
    steps: list[dict[str, Any]] = []
    stopped = f"max_steps {max_steps} reached"
    for k in range(1, max_steps + 1):
        pick, after = next_effect(d)
        if pick is None:
            stopped = (
                "no significant suggestion"
                if not any(s.significant for s in d.suggestions)
                else f"no significant suggestion lowers the {kind} error"
            )
            break
        _, before = validation_error(d)
        steps.append(
            {
                "step": k,
                "id": pick.id,
                "effect": pick.effect,
                "terms": [str(t) for t in pick.terms],
                "p_value": pick.p_value,
                "validation": kind,
                "before": before,
                "after": after,
            }
        )
        model = d.add(pick.id)
        d = diagnose(data, model, level=level, confirm=confirm, **options)
    model.info["improve"] = {"validation": kind, "steps": steps, "stopped": stopped}
    return Improvement(model, d, steps, stopped, kind)
