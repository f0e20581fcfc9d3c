"""The column layout of the store's integer tables, shared by the store (which writes them) and
the code that reads them (sample assembly, the lane-change counts).

``rec [R, 5]`` per recording: ``T_COL, A_COL, AGENT_OFF, MAP_COL, FRAME_OFF``; ``agent_span
[agents, 3]`` per agent: ``SPAN_FIRST, SPAN_LEN, SPAN_ROW`` (their meaning: the module doc of
:mod:`mpf_train.data.store`). Here, with no import of the store, so that readers below it (the
lane-change counts) need not import it back.
"""
from __future__ import annotations

T_COL, A_COL, AGENT_OFF, MAP_COL, FRAME_OFF = range(5)
SPAN_FIRST, SPAN_LEN, SPAN_ROW = range(3)

__all__ = ["T_COL", "A_COL", "AGENT_OFF", "MAP_COL", "FRAME_OFF", "SPAN_FIRST", "SPAN_LEN", "SPAN_ROW"]
