"""A FAKE Slurm (``sbatch``, ``srun``, ``scontrol``) for tests: there is no cluster here.

``sbatch`` runs the submitted array job at once, one array index after another, with the
variables Slurm sets (``SLURM_ARRAY_TASK_ID``, ``SLURM_JOB_ID``, ``--export`` values), honours
``--dependency=afterok:<id>`` (a job whose dependency failed never runs, as on Slurm), writes each
task's log where ``#SBATCH --output`` says, and records every submission in ``jobs.jsonl``. So
what datatrove's ``SlurmPipelineExecutor`` submits, and the pickled pipeline each job loads,
really run; only the scheduling is fake.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

SBATCH = r'''#!{python}
"""FAKE sbatch (tests/fake_slurm.py): run the array job now, in order."""
import json, os, re, subprocess, sys
from pathlib import Path

state = Path({state!r})
*opts, script = sys.argv[1:]
text = Path(script).read_text()
log_path = state / "jobs.jsonl"
jobs = [json.loads(line) for line in log_path.read_text().splitlines()] if log_path.exists() else []
job_id = str(1000 + len(jobs))
directive = dict(re.findall(r"^#SBATCH --([\w-]+)(?:=(.*))?$", text, re.M))
env = dict(os.environ)
dependency = ""
for opt in opts:
    if opt.startswith("--export="):
        env.update(kv.split("=", 1) for kv in opt.split("=", 1)[1].split(",") if "=" in kv)
    elif opt.startswith("--dependency="):
        dependency = opt.split("=", 1)[1]
failed = {{j["job_id"] for j in jobs if j["failed"]}}
blocked = any(dep.split(":", 1)[1] in failed for dep in dependency.split(",") if dep.startswith("afterok:"))
lo, hi = map(int, re.match(r"(\d+)-(\d+)", directive.get("array", "0-0")).groups())
codes = []
for task in range(lo, hi + 1) if not blocked else ():
    log = directive.get("output", str(state / "%A_%a.out")).replace("%A", job_id).replace("%a", str(task))
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    task_env = {{**env, "SLURM_ARRAY_TASK_ID": str(task), "SLURM_JOB_ID": job_id, "SLURM_ARRAY_JOB_ID": job_id,
                "SLURM_NODELIST": "localhost", "SLURM_CPUS_PER_TASK": directive.get("cpus-per-task", "1")}}
    with open(log, "w") as f:
        codes.append(subprocess.run(["bash", script], env=task_env, stdout=f, stderr=subprocess.STDOUT).returncode)
record = {{"job_id": job_id, "opts": opts, "directives": directive, "blocked": blocked, "returncodes": codes,
          "failed": blocked or any(codes), "command": text.strip().splitlines()[-1]}}
with open(log_path, "a") as f:
    f.write(json.dumps(record) + "\n")
print(f"Submitted batch job {{job_id}}")
'''

SRUN = r'''#!/bin/bash
# FAKE srun (tests/fake_slurm.py): drop srun's own options, run the command once
while [ $# -gt 0 ]; do
  case "$1" in
    -n|-N|--ntasks|--nodes) shift 2 ;;
    -*) shift ;;
    *) break ;;
  esac
done
exec "$@"
'''

SCONTROL = r'''#!/bin/bash
# FAKE scontrol (tests/fake_slurm.py): "show hostnames <list>" prints the list; anything else is a no-op
if [ "$1" = "show" ] && [ "$2" = "hostnames" ]; then echo "$3"; fi
'''


def install_fake_slurm(folder: Path) -> Path:
    """Write the fake commands into ``folder/bin`` (put it first on ``PATH``); returns that folder."""
    bin_dir = folder / "bin"
    bin_dir.mkdir(parents=True, exist_ok=True)
    for name, text in {"sbatch": SBATCH.format(python=sys.executable, state=str(folder)), "srun": SRUN,
                       "scontrol": SCONTROL}.items():
        path = bin_dir / name
        path.write_text(text)
        path.chmod(0o755)
    return bin_dir


def submitted_jobs(folder: Path) -> list[dict]:
    """Every job the fake ``sbatch`` in ``folder`` received, in submission order."""
    path = folder / "jobs.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
