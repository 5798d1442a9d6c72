"""The paper's experiments and the tasks each runs by default (Sec. IV), in one place for the
CLI and the runners.

Single-arm and bimanual tasks side by side, as in the paper's tables; `--tasks` on each
command chooses others.
"""

from __future__ import annotations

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
TABLE2_METHODS = (
    "no_force_vla",
    "forcevla",
    "ta_vla",
    "implicit_rdp",
    "temporal_teacher",
    "rtc",
    "rtc_trained",
    "a2c2",
    "full",
)  # Tables II and III: the paper's rows, RTC and the two rivals
