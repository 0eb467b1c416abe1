"""The precision task suite: TASKS maps a task name to its Task (see benchmarks/tasks/base.py)."""

from benchmarks.tasks.pick_place import Handover, PlaceRelative, RankBySize, StackOn
from benchmarks.tasks.touch import TouchTop

TASKS = {t.name: t for t in (TouchTop(), PlaceRelative(), StackOn(), RankBySize(), Handover())}
