"""``hapticpose hand probe``: PING every servo and read each once, in physical units."""

from __future__ import annotations

import time
from typing import Any

from hapticpose.drivers.dynamixel.bus import DynamixelBus
from hapticpose.drivers.dynamixel.config import BusConfig
from hapticpose.drivers.dynamixel.tables import LoadUnit, LoadUnitError, ModelTable


def _physical(table: ModelTable, counts: int, unit: LoadUnit) -> float | None:
    try:
        return round(table.load_to(counts, unit), 3)
    except LoadUnitError:
        return None


def probe(config: BusConfig) -> dict[str, Any]:
    """PING every servo and read each once (``hapticpose hand probe``).

    Returns:
        ``{"servos": [...], "ms_per_cycle"}``; each servo: ``id``, ``model_number``, ``model``
        (the control table used), ``position`` (raw), ``load`` (signed counts), ``load_register``
        (as stored), ``load_kind`` (``current`` / ``load``), ``load_percent`` (percent of stall
        torque) and ``load_ma`` (mA), each ``None`` when the model's data cannot give it.
        ``ms_per_cycle`` is the time of the one read cycle of all servos.
    """
    with DynamixelBus(config) as bus:
        t0 = time.perf_counter()
        state = bus.read_state()
        ms = (time.perf_counter() - t0) * 1e3
        numbers = dict(bus.reported_models)
        servos = []
        for k, sid in enumerate(state.ids):
            t = bus.tables[sid]
            counts = int(state.load[k])
            servos.append({
                "id": int(sid), "model_number": int(numbers.get(sid, t.model_number)),
                "model": t.name, "position": int(state.position[k]), "load": counts,
                "load_register": int(state.load_register[k]), "load_kind": t.load_kind.value,
                "load_percent": _physical(t, counts, LoadUnit.PERCENT),
                "load_ma": _physical(t, counts, LoadUnit.MILLIAMPERE)})
    return {"servos": servos, "ms_per_cycle": round(ms, 3)}
