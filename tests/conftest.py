"""The test processes compile with the commands' XLA settings (``sweep.use_cpu_cores``, which
every command calls first), so a run started by a command and resumed here, or compared with
one here, rounds the same way."""

from dcjax import sweep

sweep.use_cpu_cores(1)
