"""The evaluation modes of a grafted policy: one tuple that the hosts (hosts.core.flow), evaluation, the
experiment, the ablations and the report share. It imports nothing heavy, so the report stays light.

- ``base``: the host alone (the graft skipped);
- ``graft``: the host with its graft;
- ``bank_off``: zero banks (Delta == 0 exactly in strict mode, Proposition 1);
- ``bank_shuffle``: the banks rolled by one sample across the batch (each sample reads another's banks).

The order is the experiment's and the report's.
"""

from __future__ import annotations

from typing import Literal, get_args

Mode = Literal["base", "graft", "bank_off", "bank_shuffle"]
MODES: tuple[Mode, ...] = get_args(Mode)
