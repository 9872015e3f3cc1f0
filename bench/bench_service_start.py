"""CPU a service pays at each start (imports, design, node): what a restart in fault recovery,
`rig up` and every test's rig cost before the service does anything.

    python bench/bench_service_start.py [--repeats 3]
    PYTHONPATH=/path/to/other python bench/bench_service_start.py   # another checkout, to compare

Each figure is a fresh interpreter that imports the service's module and builds its node from
the default config (no Zenoh session: that part is the same for all), the best of ``--repeats``
(process CPU time; on a shared machine the minimum is the figure that means something). Also
says whether the start imported scipy.signal (~0.9 s of CPU by itself here).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = """
import json, sys, time
t0 = time.process_time()
from rig.core.config import load_config
from rig.nodes.design import design
from rig.nodes.graph import BY_NAME, service_node
import importlib
importlib.import_module("services." + sys.argv[1])
d = design(load_config(cli={}, environ={}))
if BY_NAME[sys.argv[1]].node is not None:
    service_node(d, sys.argv[1])
print(json.dumps({"cpu_s": time.process_time() - t0, "scipy_signal": "scipy.signal" in sys.modules}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    from rig.nodes.graph import NAMES

    print(f"{'service':12s} {'CPU at start [s]':>17s}  imports scipy.signal")
    for name in NAMES:
        runs = []
        for _ in range(max(1, args.repeats)):
            out = subprocess.run([sys.executable, "-c", CHILD, name], capture_output=True, text=True, timeout=300)
            if out.returncode != 0:
                sys.exit(f"bench_service_start: {name} failed: {out.stderr.strip().splitlines()[-1:]}")
            runs.append(json.loads(out.stdout))
        best = min(r["cpu_s"] for r in runs)
        print(f"{name:12s} {best:17.2f}  {'yes' if runs[0]['scipy_signal'] else 'no'}")


if __name__ == "__main__":
    main()
