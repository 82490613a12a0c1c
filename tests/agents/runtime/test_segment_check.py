"""The suite's own check for Zenoh segments (``tests/conftest.py``) fails when it should."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from realtime_harness import ROOT, env, free_port

_LEAKY = """
import os, sys, time
sys.path.insert(0, sys.argv[2])
from conftest import check_no_zenoh_segments_mapped
from cans.agents.runtime.bus import ZenohBus
from cans.agents.runtime.messages import ImuMsg
from cans.config.bus import BusConfig
import numpy as np

ep = sys.argv[1]
got = []
with ZenohBus(BusConfig(listen=[ep], connect=[]), shared_memory=True) as a:
    with ZenohBus(BusConfig(listen=[], connect=[ep]), shared_memory=True) as b:
        a.subscribe("sensor/imu", lambda k, m: got.append(m))
        assert b.wait_for_subscriber("sensor/imu", 10)
        b.publish("sensor/imu", ImuMsg(samples=np.zeros((2000, 7))))  # 112 KB: through shm
        t = time.monotonic()
        while not got and time.monotonic() < t + 10:
            time.sleep(0.01)
try:
    check_no_zenoh_segments_mapped()
except AssertionError as exc:
    print("CHECK FAILED:", exc)
else:
    print("CHECK PASSED")
"""


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_the_check_names_the_segments_a_process_with_shared_memory_maps():
    r = subprocess.run(
        [sys.executable, "-c", _LEAKY, f"tcp/127.0.0.1:{free_port()}", str(ROOT / "tests")],
        env=env(), cwd=ROOT, capture_output=True, text=True, timeout=50,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "CHECK FAILED: the test process maps Zenoh segments [" in r.stdout, r.stdout
    names = r.stdout.split("segments [", 1)[1].split("]", 1)[0]
    assert ".zenoh'" in names
    for name in names.replace("'", "").split(", "):  # removed by the check
        assert not os.path.exists(f"/dev/shm/{name}"), name
