"""The paper's experiments and the tasks each runs by default (Sec. IV), in one place for the
CLI and the runners.

Single-arm and bimanual tasks side by side, as in the paper's tables; `--tasks` on each
command chooses others.
"""

from __future__ import annotations

from fdl.methods import METHODS, NAMES

ABLATION_TASKS = (
    "usb_insertion",
    "whiteboard_wiping",
    "plug_insertion",
    "drawer_opening",
)  # Table IV
LATENCY_TASKS = ("usb_insertion", "plug_insertion")  # the latency-sensitivity study
UNSEEN_TASKS = (
    "usb_insertion",
    "object_flipping",
    "bimanual_whiteboard_wiping",
)  # Table V, `unseen` variants
# Tables II and III: the methods table's rows of group main, in its (the paper's) order
TABLE2_METHODS = tuple(name for name in NAMES if METHODS[name].group == "main")
