"""Time LAMMPS ``bond_style bpm/rotational`` on given particles and bonds (run by ``bdcouple bench dem --lammps``).

Standalone (numpy and the ``lammps`` module only), so it can run under another
Python: ``python bench_lammps.py PACK.npz STEPS`` prints one JSON line. The
LAMMPS wheel from PyPI needs its own ``lib/`` on the loader path
(LD_LIBRARY_PATH=<venv>/lib). The bond stiffnesses are placeholders of the
right order; breakage and smoothing are off, the pair style is ``zero``, so
the step is the bond computation, the neighbour/communication bookkeeping and
``fix nve/bpm/sphere``, like the project's step.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time

import numpy as np


def main() -> int:
    import lammps

    pack, steps = sys.argv[1], int(sys.argv[2])
    d = np.load(pack)
    x, r, pairs = d["x"], d["r"], d["pairs"]
    n, m = len(x), len(pairs)
    lo, hi = x.min(0) - 2 * r.max(), x.max(0) + 2 * r.max()
    tmp = tempfile.mkdtemp()
    data = os.path.join(tmp, "data.bpm")
    with open(data, "w") as f:
        f.write(f"bdcouple bench\n\n{n} atoms\n{m} bonds\n1 atom types\n1 bond types\n\n")
        f.write(f"{lo[0]} {hi[0]} xlo xhi\n{lo[1]} {hi[1]} ylo yhi\n{lo[2]} {hi[2]} zlo zhi\n\nAtoms # bpm/sphere\n\n")
        for i in range(n):  # id molecule type diameter density x y z
            f.write(f"{i + 1} 0 1 {2 * r[i]} 3492 {x[i, 0]} {x[i, 1]} {x[i, 2]}\n")
        f.write("\nBonds\n\n")
        for k, (i, j) in enumerate(pairs):
            f.write(f"{k + 1} 1 {i + 1} {j + 1}\n")
    lmp = lammps.lammps(cmdargs=["-log", "none", "-screen", "none"])
    rmax = float(r.max())
    script = f"""
units si
boundary f f f
atom_style bpm/sphere
special_bonds lj 0.0 1.0 1.0 coul 1.0 1.0 1.0
newton on off
comm_modify vel yes cutoff {4 * rmax}
read_data {data} extra/bond/per/atom 30 extra/special/per/atom 100
neighbor {rmax} bin
pair_style zero {2.2 * rmax}
pair_coeff * *
bond_style bpm/rotational break no smooth no
bond_coeff 1 1e9 1e9 1e-3 1e-3 1e30 1e30 1e30 1e30 0.0 0.0 0.0 0.0
velocity all create 1e-10 1 dist gaussian
fix 1 all nve/bpm/sphere
timestep 1e-9
thermo 0
run 5
"""
    for line in script.strip().splitlines():
        lmp.command(line)
    t0 = time.perf_counter()
    lmp.command(f"run {steps}")
    step = (time.perf_counter() - t0) / steps
    lmp.close()
    print(json.dumps({"particles": n, "bonds": m, "lammps_step_ms": 1e3 * step, "lammps_bond_updates_per_s": m / step}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
