"""One process of the multi-process sweep test (``tests/test_distributed.py``).

``python tests/multiprocess_sweep.py OUT DEVICES COORDINATOR NUM_PROCESSES PROCESS_ID``: a
vmapped sweep of four small runs over ``DEVICES`` CPU devices of this process (and the other
processes' devices, if ``NUM_PROCESSES`` > 1), one XLA thread per process, with a checkpoint
and a CSV log in ``OUT/process_<PROCESS_ID>``; process 0 saves the results as
``OUT/result.npz``.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dcjax import devices, distributed  # noqa: E402

out, count, coordinator, processes, process_id = sys.argv[1:]
if int(processes) > 1:  # first: it must come before JAX's backends start
    distributed.initialize(coordinator, int(processes), int(process_id))
devices.use_cpu_cores(int(count), threads=1)

import jax  # noqa: E402
import numpy as np  # noqa: E402

from dcjax import dqn, parallel, sweep  # noqa: E402
from tests.tests_helpers import small_trainer  # noqa: E402

mine = Path(out) / f"process_{process_id}"
mine.mkdir(parents=True, exist_ok=True)
seeds, hparams, settings = sweep.grid(dqn.HParams(lr=3e-3), 4)
result = sweep.run(
    small_trainer(),
    sweep.run_keys(seeds),
    hparams,
    settings=settings,
    mode="vmap",
    checkpoint_path=mine / "sweep.ckpt",
    checkpoint_every=1,
    csv_path=mine / "log.csv",
    progress=False,
)
if distributed.is_writer():
    np.savez(
        Path(out) / "result.npz",
        params=np.asarray(result.state.params),
        devices=np.asarray(jax.device_count()),
        **{f"metric_{k}": v for k, v in result.metrics.items()},
    )
# the runs axis spans every process's devices, this process executing its share of the runs
mesh = parallel.Executor(small_trainer(), 4, "vmap").mesh
mine = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)
print("ok", jax.process_index(), jax.process_count(), mesh.devices.size, mine)
