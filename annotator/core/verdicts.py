"""A reviewer's verdict on a mismatch span (paper Sec. IV-C): the codes files and the store use.

``FN`` (false negative): the prediction is wrong. ``AG`` (arguable): the prediction is a
reasonable reading of the frame, and the coarse anchor segment is what disagrees.
"""

from __future__ import annotations

VERDICT_FN = "FN"
VERDICT_AG = "AG"
VERDICT_CODES = (VERDICT_FN, VERDICT_AG)
