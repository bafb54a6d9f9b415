"""Foundation demo: two processes exchange a medor_msgs/ClothMesh and a PredictRollouts call over DDS.

Starts ``tools/dds_peer.py serve`` (publisher + no-motion rollout service) in one process and
``tools/dds_peer.py client`` in another, prints what the client received, then stops the server.
Discovery stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless set).
This is the smallest real thing the graph has until the simulator issue lands.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

PEER = Path(__file__).resolve().parent / "dds_peer.py"


def main() -> int:
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("PYTHONUNBUFFERED", "1")
    server = subprocess.Popen([sys.executable, str(PEER), "serve"], env=env)
    try:
        return subprocess.run([sys.executable, str(PEER), "client"], env=env, timeout=60).returncode
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()


if __name__ == "__main__":
    sys.exit(main())
