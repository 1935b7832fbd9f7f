"""The service builds its cycle complete: the watchdog, the focus link, the power audit and
the bus hooks are the cycle's from construction (no room is started: devices connect in
``start``)."""

from __future__ import annotations

from niuts_daemon.config import load_config
from niuts_daemon.service import Service
from tests.paths import DEFAULT_CONFIG


async def test_the_cycle_is_built_complete_and_operations_ask_the_service():
    svc = Service(load_config(DEFAULT_CONFIG))
    try:
        c = svc.cycle
        assert c.watchdog is svc.watchdog and c.focus is svc.focus
        assert c.cycle_hooks is svc.ctx.cycle_hooks and c.alive_hooks is svc.ctx.alive_hooks
        assert c.on_power == svc._power_written
        assert not svc.off_path_ready(), "the watchdog's thread starts with the service, not before"
        assert svc.treatment_record is None and svc.session_recorder is None
        assert svc.ops.svc is svc and svc.ops.supervisor is svc.supervisor and svc.ops.controls is svc.controls
        before = c.servo_state
        svc.restart_servo()
        assert c.servo_state is not before
        assert svc.template_kind == "first frame"
    finally:
        svc.watchdog.stop()  # never started: harmless
        await svc.ctx.close()
