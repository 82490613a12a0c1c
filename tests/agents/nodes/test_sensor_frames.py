"""``--frames N`` beyond a source's own length reaches a realtime sensor (issue 15, item 9:
``cans run --mode realtime --source synthetic:1 --frames 600`` used to end after 300)."""

from __future__ import annotations

from pathlib import Path

from cans.agents.nodes.sensor import SensorAgent
from cans.agents.runtime.agent import RunContext
from cans.agents.runtime.bus import InProcessBus
from cans.agents.runtime.process import build_parser
from cans.agents.runtime.supervisor import Supervisor
from cans.config import CansConfig


def test_the_supervisor_passes_frames_and_the_process_reads_them(tmp_path: Path):
    sup = Supervisor(CansConfig(), tmp_path, source="synthetic:1", frames=600)
    cmd = sup._command(sup.agents["sensor"])
    assert cmd[cmd.index("--frames") + 1] == "600"
    args = build_parser().parse_args(cmd[cmd.index("--agent") :])
    assert args.frames == 600 and args.source == "synthetic:1"


def test_a_realtime_sensor_reads_600_synthetic_frames(tmp_path: Path):
    cfg = CansConfig()
    cfg = cfg.model_copy(
        update={"launch": cfg.launch.model_copy(update={"sensor_ready_timeout_s": 0.0})}
    )
    ctx = RunContext(
        config=cfg, out_dir=tmp_path, source="synthetic:1", runtime="realtime", frames=600
    )
    with InProcessBus() as bus:
        sensor = SensorAgent(bus, ctx, pace="max")
        sensor.setup()
        try:
            assert sum(1 for _ in sensor._source.handles()) == 600  # synthetic: 300 alone
        finally:
            sensor.close()
