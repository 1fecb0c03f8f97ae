"""`exo status` against a real router process: alive processes, rates, and the last fault."""

import json
import subprocess
import time

from conftest import exo_cmd, run_exo, set_args, wait_for

from shared import keys
from shared.node import Node


def test_status_shows_alive_rates_and_the_routers_last_fault(overrides, cfg):
    router = subprocess.Popen(exo_cmd(*set_args(overrides), "router", "--duration", "40"))
    try:
        with Node("tester", cfg) as node:
            alive = set()
            node.session.liveliness().declare_subscriber(keys.ALL_ALIVE, lambda s: alive.add(str(s.key_expr)),
                                                         history=True)
            assert wait_for(lambda: keys.alive("router") in alive, 20)
            node.fault("test_fault", "injected by the test", severity="hold", leg="left")
            time.sleep(0.3)
            proc = run_exo(*set_args(overrides), "status", "--window", "1", "--json", timeout=60)
        assert proc.returncode == 0, proc.stderr[-2000:]
        status = json.loads(proc.stdout)
        assert "router" in status["alive"]
        assert status["last_fault"]["code"] == "test_fault" and status["last_fault"]["service"] == "tester"
        assert status["rates_hz"].get(keys.health("router"), 0) > 0
    finally:
        router.terminate()
        assert router.wait(15) == 0
