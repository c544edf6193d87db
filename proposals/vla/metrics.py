"""What a proposal model gets right on labelled rows: one definition for validation, evaluation and the tests.

Owns `proposal_metrics(outputs, labels, present)` over numpy arrays (from the torch model or the JAX port):

* `binding_accuracy`: argmax of the binding logits is the target slot, over valid rows; `binding_chance`:
  the mean of 1 / (present slots) over the same rows (a uniform guess among present ports);
* `regime_accuracy`, `stage_accuracy` (against `next_stage`), `recovery_accuracy`, `valid_accuracy`;
* `shift_error_mm_mean`, `shift_error_mm_p90`: Euclidean error of the predicted fixture shift, over valid
  rows; `shift_error_mm_zero_mean`: the same for predicting no shift (the reference it must beat);
  `shifted_error_mm_mean`: over valid rows whose fixture moved more than 0.5 mm;
* `abstain_precision`, `abstain_recall`: abstaining (valid probability < 0.5) as the detection of invalid
  instructions (NaN where undefined: no abstentions / no invalid rows); `rows`, `valid_rows`.

Numpy only.
"""

from __future__ import annotations

import numpy as np


def _mean(values) -> float:
    values = np.asarray(values, np.float64)
    return float(values.mean()) if values.size else float("nan")


def proposal_metrics(outputs: dict, labels: dict, present) -> dict:
    outputs = {name: np.asarray(value) for name, value in outputs.items()}
    valid = np.asarray(labels["valid"], bool)
    present = np.asarray(present, bool)
    target = np.asarray(labels["target_slot"])
    binding = np.argmax(outputs["binding_logits"], axis=-1)
    error_mm = np.linalg.norm(outputs["shift"] - labels["shift"], axis=-1)[valid] * 1000
    zero_mm = np.linalg.norm(np.asarray(labels["shift"]), axis=-1)[valid] * 1000
    abstain = outputs["valid_logit"] < 0  # sigmoid < 0.5
    invalid = ~valid
    caught = abstain & invalid
    return {
        "rows": int(len(valid)), "valid_rows": int(valid.sum()),
        "binding_accuracy": _mean((binding == target)[valid]),
        "binding_chance": _mean(1.0 / np.maximum(present.sum(axis=-1), 1)[valid]),
        "regime_accuracy": _mean(np.argmax(outputs["regime_logits"], -1) == labels["regime"]),
        "stage_accuracy": _mean(np.argmax(outputs["stage_logits"], -1) == labels["next_stage"]),
        "recovery_accuracy": _mean((outputs["recovery_logit"] > 0) == np.asarray(labels["recovery"], bool)),
        "valid_accuracy": _mean(~abstain == valid),
        "shift_error_mm_mean": _mean(error_mm),
        "shift_error_mm_p90": float(np.percentile(error_mm, 90)) if error_mm.size else float("nan"),
        "shift_error_mm_zero_mean": _mean(zero_mm),
        "shifted_error_mm_mean": _mean(error_mm[zero_mm > 0.5]),
        "abstain_precision": float(caught.sum() / abstain.sum()) if abstain.any() else float("nan"),
        "abstain_recall": float(caught.sum() / invalid.sum()) if invalid.any() else float("nan"),
    }
