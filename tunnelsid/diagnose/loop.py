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


VALIDATIONS = ("auto", "press", "confirmation")


def validation_error(diagnosis: Diagnosis, validation: str = "auto") -> tuple[str, float]:
    """(kind, value) of the diagnosed model's validation error: ``confirmation`` rms at the
    held-out points when there are any (``auto``) or always (``confirmation``), else
    ``press`` (sqrt(PRESS / N)). ``press`` keeps the confirmation points out of every
    choice, so that their statistics stay an independent check of the final model."""
    if validation not in VALIDATIONS:
        raise BadInput(f"improve: validation {validation!r}: expected one of {VALIDATIONS}")
    c = diagnosis.confirmation
    has = bool(c and c.get("n") and c.get("rms") is not None)
    if validation == "confirmation" and not has:
        raise BadInput("improve: validation 'confirmation': the data hold no confirmation points")
    if has and validation != "press":
        return "confirmation", float(c["rms"])
    m = diagnosis.model
    return "press", math.sqrt(m.press / m.n_points) if m.press else math.inf


def next_effect(
    diagnosis: Diagnosis, *, max_terms: int | None = None, validation: str = "auto"
) -> tuple[Suggestion | None, float]:
    """The best-ranked significant suggestion that lowers the validation error (and keeps the
    model within ``max_terms`` terms), and the validation error after it (None, current when
    there is none)."""
    kind, current = validation_error(diagnosis, validation)
    room = math.inf if max_terms is None else max_terms - len(diagnosis.model.terms)
    for s in diagnosis.suggestions:
        after = s.confirmation_rms_after if kind == "confirmation" else s.validation_rms_after
        if s.significant and after is not None and after < current and len(s.terms) <= room:
            return s, float(after)
    return None, current


def improve(
    data: Any,
    model: Any,
    *,
    confirm: Any = None,
    max_steps: int = 4,
    max_terms: int | None = None,
    validation: str = "auto",
    level: float = 0.01,
    **options: Any,
) -> Improvement:
    """Add the best significant suggestion while the validation error falls (see the module
    doc); ``options`` go to :func:`tunnelsid.diagnose.diagnose` (``exclude``, ``knots``...).
    ``validation`` is the error that must fall (:func:`validation_error`). ``max_terms``
    caps the model's size (a suggestion that would pass it is skipped), e.g. to keep the
    mean leverage p / N low enough for leave-one-out errors to mean something.
    ``model.history`` of the result holds every version; ``steps`` what each added."""
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 0:
        raise BadInput(f"improve: max_steps {max_steps!r}: expected an integer >= 0")
    if max_terms is not None and (
        isinstance(max_terms, bool) or not isinstance(max_terms, int) or max_terms < 1
    ):
        raise BadInput(f"improve: max_terms {max_terms!r}: expected an integer >= 1")
    model = as_model(model)
    d = diagnose(data, model, level=level, confirm=confirm, **options)
    kind, _ = validation_error(d, validation)
    steps: list[dict[str, Any]] = []
    stopped = f"max_steps {max_steps} reached"
    for k in range(1, max_steps + 1):
        pick, after = next_effect(d, max_terms=max_terms, validation=validation)
        if pick is None:
            stopped = (
                "no significant suggestion"
                if not any(s.significant for s in d.suggestions)
                else f"no significant suggestion lowers the {kind} error"
                + ("" if max_terms is None else f" within {max_terms} terms")
            )
            break
        _, before = validation_error(d, validation)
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
