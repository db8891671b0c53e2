"""Command line: `cfc-tune`, `cfc-verify` and `cfc-sensitivity` (console scripts in pyproject.toml).

    cfc-tune --preset paper-example-1 --out runs/ex1                 # tune, verify, print the table
    cfc-tune --preset paper-example-1 --out runs/ex1 --resume        # continue after Ctrl-C or a kill
    cfc-tune --preset paper-example-1 --out runs/ex1 --resume auto   # continue if there is a run, else start
    cfc-tune --preset paper-example-1 --out runs/tiny --iterations 3 --paths 16 --horizon 2
    cfc-tune --config tuning/configs/paper_example_2_amended.toml --out runs/ex2
    cfc-verify runs/ex1/gains.json --preset paper-example-1 --paths 3000 --seed 1
    cfc-sensitivity runs/ex1/gains.json --preset paper-example-1 --paths 256

--horizon/--dt set the scenario's horizon and step (checks, verification, and the minibatches
unless --tune-horizon is shorter). Exit codes: 0 verified, 3 finished but not verified, 2 bad
input (`error: ...` on stderr, before any simulation starts), 130 Ctrl-C (cfc-tune: checkpoint
saved; the same command with --resume continues it and gives the result an uninterrupted run
would have given; so does a run killed outright, e.g. by SIGKILL, from its last checkpoint).
Under torchrun both commands share their batches over the ranks and give the same result
(docs/scaling.md); there 1 means that a rank failed, and "not verified" exits 0 (torchrun
takes every nonzero code for a failure, and would restart a finished job on it).

--resume continues the run in --out and refuses when there is none; --resume auto continues it
when there is one and starts afresh when there is none. Both refuse a checkpoint of another
job (another scenario content, plant source or setting), naming what differs.

Precedence of settings: built-in defaults < the --config file < command-line flags.

This package is the leaf of `tuning`: it parses, checks the options up front, prints and maps
errors to exit codes; what a run does is the library's (tuning.job assembles the job, tuning.run
runs it). Modules: parsers (argparse, options -> requests), preflight (the shared up-front
checks), progress, exits (exit codes, bad input, Ctrl-C), tune, verify, sensitivity (the three
commands; cfc-sensitivity's entry point is tuning.cli.sensitivity:main). `python -m tuning.cli`
runs cfc-tune, `python -m tuning.cli.sensitivity` cfc-sensitivity.

Process-wide state: the commands (not the library) set torch's intra-op threads
(`--threads`, torch.set_num_threads) and raise dynamo's recompile limit
(tuning.process.allow_recompiles) for the rest of the process; nothing else global is changed.
"""

from __future__ import annotations

from .progress import Progress
from .tune import tune_main
from .verify import verify_main

__all__ = ["Progress", "tune_main", "verify_main"]
