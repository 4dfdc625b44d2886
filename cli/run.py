"""``btfbench run CONFIG [--out DIR] [--force] [--quick] [--materials A,B] [--workers N | --scheduler ADDRESS]``: run an experiment
config (:func:`btfbench.experiments.runner.run`): the paper's table and figures plus the beyond-the-paper studies,
written with ``REPORT.md`` under ``--out``.  ``--materials`` runs only the named materials of the config (one
material of ``paper`` at 256^2, say); a name the config lacks is an error before anything runs.

``--workers N`` (a LocalCluster of N single-threaded worker processes on 127.0.0.1, dashboard with
``--dashboard``) or ``--scheduler ADDRESS`` (an existing Dask cluster, whose workers must see the output folder
and every material path under the same paths) runs the steps -- materials, fits, scores, sections -- as tasks
(:mod:`btfbench.experiments.cluster`; a bar over steps), into the same step cache: the report and the records are
those of a run without them, apart from wall-clock times.
"""

from __future__ import annotations

import functools

from btfbench.cli.dask_options import add_cluster_arguments, cluster_client, task_bar

# btfbench.experiments, btfbench.fitting and btfbench.models (numpy, jax) are imported inside run():
# `btfbench run --help` imports no numpy.

HELP = "run an experiment config (TOML) and write tables, figures and a report"
USES_JAX = True


def add_arguments(p) -> None:
    p.add_argument("config", help="path or name of a config in experiments/ (table1, quick)")
    p.add_argument("--out", default=None)
    p.add_argument("--force", action="store_true", help="refit even when a cached fit exists")
    p.add_argument("--quick", action="store_true", help="small materials, finishes in minutes")
    p.add_argument("--materials", default=None, metavar="A,B",
                   help="run only these materials of the config (comma-separated names of its [materials])")
    add_cluster_arguments(p, what="run the steps (fits, scores, sections)", sees="the output folder and every "
                                                                               "material path")


def _materials(args):
    if args.materials is None:
        return None
    return [m.strip() for m in str(args.materials).split(",") if m.strip()]


def run(args) -> int:
    from btfbench.experiments import runner

    materials = _materials(args)
    if materials is not None:  # a name the config lacks fails here, before a cluster starts or anything runs
        from btfbench.experiments.config import load_config

        runner.select_materials(load_config(args.config), materials)

    if args.workers is None and args.scheduler is None:
        runner.run(args.config, out=args.out, force=args.force, quick=args.quick, materials=materials)
        return 0
    from btfbench.fitting.distributed import setup_plugin
    from btfbench.models.plugins import load_plugins

    with cluster_client(args) as client, task_bar("run", unit="step") as on_step:
        if args.plugin:  # the workers look models up by id too (a config's own plugins go with the config)
            client.register_plugin(setup_plugin(functools.partial(load_plugins, list(args.plugin))))
        runner.run(args.config, out=args.out, force=args.force, quick=args.quick, client=client, on_step=on_step,
                   materials=materials)
    return 0
