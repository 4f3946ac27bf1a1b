"""flockrl-export, top to bottom: a checkpoint's GNN (its protocol in the config, as flockrl-eval
takes it) written as one robot's control period, ONNX or C, with its manifest
(:func:`flockrl.flight.export.export`), into ``export.out`` or ``<run dir>/model``.

    flockrl-export checkpoint=outputs/runs/<time>                       # controller.onnx + manifest.json
    flockrl-export checkpoint=outputs/runs/<time> export.format=c       # controller.c, dependency-free C99
    flockrl-export checkpoint=RUN comms.message_dtype=float16           # messages of 24 bytes at K = 3
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from flockrl.app import rundir
from flockrl.app.eval_app import controller, start
from flockrl.app.factory import Run
from flockrl.errors import BadInput
from flockrl.files import writable


def main(run: Run) -> dict:
    from flockrl.flight.export import export  # onnx: the [fly] extra

    e = run.cfg.export
    out = Path(e.out) if e.out else run.out / rundir.MODEL
    if e.out:  # where the model goes, before any work (the run directory was checked already)
        writable(out, "export.out", folder=True)
    with rundir.lock(run.out):
        if start(run.out, run.config_dict(), app="export", result=rundir.EXPORT):
            print(f"flockrl: {run.out} holds this export: nothing to do")
            return rundir.read_results(run.out, rundir.EXPORT)
        name, policy = controller(run)
        if name != "gnn":
            raise BadInput(
                f"policy={name} is an expert: flockrl-export exports a trained GNN (policy=gnn checkpoint=PATH)"
            )
        path, _ = run.checkpoint
        source = {"checkpoint": str(path.resolve()), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
        manifest = export(
            policy,
            run.test_scenario,
            out,
            format=e.format,
            max_neighbours=e.max_neighbours,
            message_dtype=run.cfg.comms.message_dtype,
            source=source,
        )
        made = json.loads(manifest.read_text())
        message = made["message"]
        print(
            f"exported {path} as {out / made['model']} and {manifest}: K={made['K']}, up to "
            f"{made['max_neighbours']} neighbours, messages of {message['bytes']} bytes ({message['dtype']})"
        )
        summary = {"model": str(out / made["model"]), "manifest": str(manifest), **source}
        rundir.write_results(
            run.out,
            json.dumps(summary, indent=1),
            "the model is written: run the same command again to write its summary",
            rundir.EXPORT,
        )
        return summary
