"""The ``ctflow`` command line: the only place that prints and exits.

Every user error is one line on stderr and exit code 2; a failed stage exits
with 1. Set ``CTFLOW_DEBUG=1`` to see tracebacks of internal errors.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from .errors import CtflowError

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, no_args_is_help=True,
                  help="ctflow: X-ray CT data to finite-element models, as a cached dask workflow.")

WorkflowArg = Annotated[Path, typer.Argument(help="the workflow file (workflow.toml)")]
SetOpt = Annotated[list[str] | None, typer.Option("--set", help="STAGE.KEY=VALUE (TOML value); may repeat")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print one JSON object on stdout")]


def _err(line: str) -> None:
    sys.stderr.write(f"ctflow: {line}\n")
    sys.stderr.flush()


def _load(path: Path, sets: list[str] | None):
    from .config import parse_override
    from .workflow import Workflow

    overrides: dict[str, Any] = {}
    for text in sets or []:
        k, v = parse_override(text)
        overrides[k] = v
    return Workflow.load(path, overrides)


def _print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=None, sort_keys=False) + "\n")
    sys.stdout.flush()


class _Progress:
    """Stage and chunk progress on stderr: a live bar on a terminal, lines otherwise."""

    def __init__(self, names: list[str]):
        from rich.console import Console

        self.console = Console(stderr=True)
        self.live = self.console.is_terminal
        self.bars: dict[str, Any] = {}
        self.names = names
        self.progress = None
        if self.live:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
            )

            self.progress = Progress(TextColumn("{task.description:<24}"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("{task.fields[state]}"), TimeElapsedColumn(),
                                     console=self.console, transient=False)

    def __enter__(self):
        if self.progress is not None:
            self.progress.start()
        return self

    def __exit__(self, *exc):
        if self.progress is not None:
            self.progress.stop()

    def _bar(self, stage: str):
        if stage not in self.bars and self.progress is not None:
            self.bars[stage] = self.progress.add_task(stage, total=None, state="running")
        return self.bars.get(stage)

    def __call__(self, event: str, info: dict[str, Any]) -> None:
        if event == "dashboard":
            self.console.print(f"dask dashboard: {info['url']}")
            return
        if event == "log":  # --verbose: a line of the workers' output
            self.console.print(info["line"], markup=False, highlight=False, soft_wrap=True)
            return
        stage = info.get("stage", "?")
        if event == "progress":
            bar = self._bar(stage)
            if bar is not None:
                self.progress.update(bar, total=info["total"], completed=info["done"],
                                     state=f"running ({info.get('label', 'chunks')})")
            return
        text = event + (f" in {info.get('seconds', 0):.2f} s" if event == "computed" else "")
        if info.get("error") and event != "failed":  # a failure's cause is its one line at the end
            text += f": {info['error']}"
        if self.progress is not None:
            bar = self._bar(stage)
            total = self.progress.tasks[bar].total or 1
            self.progress.update(bar, total=total, completed=total, state=text)
        else:
            self.console.print(f"{stage:<16} {text}", highlight=False, soft_wrap=True)


@app.command()
def init(
    folder: Annotated[Path, typer.Argument(help="where to write them (created when missing)")],
    force: Annotated[bool, typer.Option("--force", help="overwrite files that exist")] = False,
    from_: Annotated[Path | None, typer.Option("--from", help="a scan or volume file: write a workflow for it "
                                                "(the task that reads it says its stages)")] = None,
) -> None:
    """Write the example workflows (quick, hand, industrial, from-tiff, sweep-cutoff, large) and the sample data
    into a folder, with paths that work there; or, with --from FILE, one workflow for that file."""
    if from_ is not None:
        target = _init_from(from_, folder, force=force)
        print(f"wrote {target}")
        print(f"next: ctflow run {target}")
        return
    from .examples import init as write_examples

    written = write_examples(folder, force=force)
    flows = [p for p in written if p.suffix == ".toml"]
    print(f"wrote {len(flows)} workflows and {len(written) - len(flows)} sample files into {folder}:")
    for p in flows:
        print(f"  {p}")
    print(f"  {folder / 'data' / 'sample'}/ (the samples that from-tiff.toml loads)")
    print(f"next: ctflow run {folder / 'quick.toml'}")


def _init_from(source: Path, folder: Path, *, force: bool) -> Path:
    """Write ``folder/<name>.toml``: the stages that the first task whose ``describe_file`` reads ``source`` gives."""
    import re

    import tomlkit

    from .errors import WorkflowError
    from .registry import get_task, known_tasks

    if not source.exists():
        raise WorkflowError(f"init --from {source}: no such file or folder")
    if folder.exists() and not folder.is_dir():
        raise WorkflowError(f"init {folder}: is a file; give a folder (new or empty)")
    answer, readers = None, []
    for name in known_tasks():
        task = get_task(name)
        if task.describe_file is None:
            continue
        readers.append(name)
        try:
            answer = task.describe_file(source, folder)
        except (ValueError, OSError) as e:
            raise WorkflowError(f"init --from {source}: {e}") from e
        if answer:
            break
    if not answer:
        raise WorkflowError(f"init --from {source}: no task reads this file (asked: {', '.join(readers) or 'none'})")
    name = re.sub(r"[^A-Za-z0-9_.-]+", "-", source.name.split(".")[0]).strip("-.") or "scan"
    target = folder / f"{name}.toml"
    if target.exists() and not force:
        raise WorkflowError(f"init --from {source}: {target} exists; pass --force to overwrite it, or give another "
                            "folder")
    doc = tomlkit.document()
    doc.add(tomlkit.comment(f"written by ctflow init --from {source}"))
    doc.add("workflow", tomlkit.table().add("name", name).add("store", ".ctflow")
            .add("description", str(answer.get("description", ""))))
    stages = tomlkit.table(is_super_table=True)
    for stage, table in answer["stages"].items():
        out = tomlkit.table()
        for key, value in table.items():
            if isinstance(value, dict):
                inline = tomlkit.inline_table()
                inline.update(value)
                value = inline
            out.add(key, value)
        stages.add(stage, out)
    doc.add("stages", stages)
    folder.mkdir(parents=True, exist_ok=True)
    target.write_text(tomlkit.dumps(doc), encoding="utf-8")
    return target


@app.command()
def run(
    workflow: WorkflowArg,
    set_: SetOpt = None,
    only: Annotated[list[str] | None, typer.Option("--only", help="run this stage and its upstream")] = None,
    force: Annotated[list[str] | None, typer.Option("--force", help="recompute this stage and its downstream")] = None,
    scheduler: Annotated[str | None, typer.Option(help="local | threads | sync | tcp://HOST:PORT")] = None,
    dashboard: Annotated[bool, typer.Option("--dashboard", help="print the dask dashboard URL; keep the cluster up until Ctrl-C")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="show the workers' output live (it goes to the run's log file)")] = False,
    json_: JsonOpt = False,
) -> None:
    """Compute every stage that is not cached.

    The workers' output goes to ``<store>/runs/<run>.log``; a failed stage is one
    line with its cause and that file's path."""
    wf = _load(workflow, set_)
    board = None
    if dashboard:
        from .dashboard.server import DashboardServer
        from .keys import cache_dir

        board = DashboardServer(workflow, port=0, log=cache_dir() / "dashboard.log").start()
        _err(f"ctflow dashboard: {board.login_url}")

    def keep_open(client) -> None:
        _err(f"run finished; dask dashboard at {client.dashboard_link}"
             + (f", ctflow dashboard at {board.login_url}" if board else "") + "; press Ctrl-C to stop")
        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            pass

    try:
        with _Progress(wf.stages) as progress:
            result = wf.run(scheduler, only=only or (), force=force or (), dashboard=dashboard,
                            on_event=progress, keep_open=keep_open if dashboard else None, verbose=verbose)
    finally:
        if board is not None:
            board.stop()
    if json_:
        _print_json(result.to_json())
    else:
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"{result.workflow}: {result.seconds:.2f} s, store {result.store}")
        for col in ("stage", "task", "status", "seconds", "key"):
            table.add_column(col)
        for name, s in result.stages.items():
            why = s.note if s.status == "failed" else (s.error or s.note)  # a failure's cause: below
            table.add_row(name, s.task, s.status + (f" ({why})" if why else ""), f"{s.seconds:.2f}", s.key[:12])
        Console().print(table)
        if result.ok:
            from .summary import lines

            print("\n".join(lines(wf, result)))
    if result.record_error:
        _err(result.record_error)
    if not result.ok:
        log = result.worker_log
        for name in result.failed:
            s = result.stages[name]
            where = f"; log: {log}" if log and s.status == "failed" else ""
            _err(f"stage {name} ({s.task}) {s.status}: {s.error}{where}")
        raise typer.Exit(1)


@app.command()
def sweep(
    workflow: WorkflowArg,
    param: Annotated[list[str] | None, typer.Option("--param", help="STAGE.KEY=V1,V2,... or STAGE.KEY=START:STOP:STEP; may repeat (a full grid)")] = None,
    set_: SetOpt = None,
    scheduler: Annotated[str | None, typer.Option(help="local | threads | sync | tcp://HOST:PORT")] = None,
    out: Annotated[Path | None, typer.Option("-o", "--output", help="results.csv; .json, .png and .svg are written beside it")] = None,
    json_: JsonOpt = False,
) -> None:
    """Run a grid of parameter variants as one dask graph, sharing cached stages."""
    from .config import parse_override
    from .sweep import parse_param
    from .sweep import sweep as run_sweep

    params: dict[str, list[Any]] = {}
    for text in param or []:
        k, values = parse_param(text)
        params[k] = values
    overrides = dict(parse_override(t) for t in set_ or [])
    with _Progress([]) as progress:
        result = run_sweep(workflow, params, overrides=overrides, scheduler=scheduler, on_event=progress)
    if out is not None:
        if out.suffix.lower() != ".csv":
            raise CtflowError(f"-o {out}: give a .csv path; the .json, .png and .svg are written beside it")
        out.parent.mkdir(parents=True, exist_ok=True)
        result.write_csv(out)
        out.with_suffix(".json").write_text(json.dumps(result.to_json(), indent=1))
        result.plot(out)
    if json_:
        _print_json(result.to_json())
    else:
        from rich.console import Console
        from rich.table import Table

        metrics = result.varying_metrics(limit=8)
        hidden = len(result.metric_names()) - len(metrics)
        table = Table(title=f"sweep of {result.workflow}: {len(result.variants)} variants, {result.seconds:.1f} s",
                      caption=f"{hidden} more metrics in --json and -o results.csv" if hidden else None)
        for col in [*result.params, "status", *metrics]:
            table.add_column(col)
        for v in result.variants:
            cells = [str(v["params"][k]) for k in result.params] + [v["status"]]
            for m in metrics:
                val = v["metrics"].get(m, "")
                cells.append(f"{val:.4g}" if isinstance(val, float) else str(val))
            table.add_row(*cells)
        Console().print(table)
    if not result.ok:
        for v in result.variants:
            if v["status"] != "ok":
                _err(f"variant {v['params']} failed at {', '.join(v['failed'])}")
        raise typer.Exit(1)


@app.command()
def status(workflow: WorkflowArg, set_: SetOpt = None, json_: JsonOpt = False) -> None:
    """Say which stages are cached, stale or missing."""
    wf = _load(workflow, set_)
    states = wf.status()
    if json_:
        _print_json({"workflow": wf.name, "store": str(wf.store.root), "stages": states})
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{wf.name}: store {wf.store.root}")
    for col in ("stage", "task", "status", "key"):
        table.add_column(col)
    for name, s in states.items():
        table.add_row(name, s["task"], s["status"], s["key"][:12])
    Console().print(table)


@app.command()
def verify(
    workflow: WorkflowArg,
    set_: SetOpt = None,
    quarantine: Annotated[bool, typer.Option("--quarantine", help="move corrupt entries aside so the next run recomputes them")] = False,
    json_: JsonOpt = False,
) -> None:
    """Check each stage's artifact against the checksums in its meta.json; exit 1 when one is corrupt."""
    wf = _load(workflow, set_)
    report = wf.verify(quarantine=quarantine)
    if json_:
        _print_json({"workflow": wf.name, "store": str(wf.store.root), "stages": report})
    else:
        for name, r in report.items():
            extra = f": {', '.join(r['files'][:5])}" if r["files"] else ""
            print(f"{name:<16} {r['status']}{extra}{' (quarantined)' if r.get('quarantined') else ''}")
    corrupt = [n for n, r in report.items() if r["status"] == "corrupt"]
    if corrupt:
        _err(f"corrupt artifacts: {', '.join(corrupt)}" + ("" if quarantine else "; ctflow verify --quarantine, "
                                                            "or the next run, recomputes them"))
        raise typer.Exit(1)


@app.command()
def explain(workflow: WorkflowArg, stage: str, set_: SetOpt = None) -> None:
    """Say why a stage is not cached: which parameter, input or code version differs."""
    wf = _load(workflow, set_)
    for line in wf.explain(stage):
        print(line)


@app.command()
def cluster(workflow: WorkflowArg, set_: SetOpt = None) -> None:
    """Print the cluster that ``run`` would start from [workflow.cluster]: the batch job script
    (SLURM, PBS, ...) or the Kubernetes spec. Nothing is submitted."""
    from .clusters import describe

    wf = _load(workflow, set_)
    print(describe(wf.config.workflow.cluster))


@app.command()
def show(workflow: WorkflowArg, stage: str, set_: SetOpt = None, json_: JsonOpt = False) -> None:
    """Print a stage's metadata (meta.json)."""
    wf = _load(workflow, set_)
    meta = wf.meta(stage)
    if json_:
        _print_json(meta)
        return
    from rich.console import Console
    from rich.pretty import Pretty

    shown = {k: v for k, v in meta.items() if k not in ("checksums", "key_parts")}
    shown["files"] = len(meta.get("checksums", {}))
    Console().print(Pretty(shown, expand_all=False))


@app.command()
def graph(workflow: WorkflowArg, out: Annotated[Path, typer.Option("-o", "--output", help=".dot, .svg or .png")],
          set_: SetOpt = None) -> None:
    """Draw the stage graph, coloured by cache state."""
    from .render import draw

    wf = _load(workflow, set_)
    draw(wf.config, wf.status(), out)
    print(out)


@app.command()
def export(workflow: WorkflowArg, stage: str, out: Annotated[Path, typer.Option("-o", "--output")],
           set_: SetOpt = None) -> None:
    """Write a stage's artifact in the format that the output's extension names."""
    wf = _load(workflow, set_)
    for p in wf.export(stage, out):
        print(p)


@app.command()
def preview(workflow: WorkflowArg, stage: str,
            out: Annotated[Path, typer.Option("-o", "--output", help="the file to write (its task says which kinds)")],
            name: Annotated[str | None, typer.Option("--name", help="which of the stage's previews; its first by default")] = None,
            set_: SetOpt = None,
            scheduler: Annotated[str | None, typer.Option(help="local | threads | sync | tcp://HOST:PORT")] = None) -> None:
    """A quick look at a stage before running it (a reconstruction's strip of trial centres, say)."""
    wf = _load(workflow, set_)
    for p in wf.preview(stage, out, name=name, scheduler=scheduler):
        print(p)


@app.command()
def gc(
    workflow: Annotated[Path | None, typer.Argument(help="a workflow file, to find its store")] = None,
    store: Annotated[Path | None, typer.Option(help="the store directory (instead of a workflow)")] = None,
    keep_runs: Annotated[int | None, typer.Option(min=0, help="keep what the newest N runs use (default: all runs)")] = None,
    max_size: Annotated[str | None, typer.Option(help="remove least recently used entries until the store fits, e.g. 20G")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run")] = False,
    json_: JsonOpt = False,
) -> None:
    """Remove store entries that no kept run uses, least recently used first."""
    from .store import parse_size
    from .stores import open_store

    if store is None:
        if workflow is None:
            raise CtflowError("gc: give a workflow file or --store DIR")
        store_root = _load(workflow, None).config.store_url
    else:
        store_root = str(store)
    st = open_store(store_root)
    if not st.root.is_dir():
        raise CtflowError(f"{st.root}: no such store")
    report = st.gc(keep_runs=keep_runs, max_size=parse_size(max_size) if max_size else None, dry_run=dry_run)
    if json_:
        _print_json(report)
    else:
        verb = "would remove" if dry_run else "removed"
        print(f"{verb} {len(report['removed'])} entries ({report['freed_bytes'] / 1e6:.1f} MB), "
              f"{report['leftovers_removed']} leftovers; {report['kept_entries']} entries kept, "
              f"{report['size_bytes'] / 1e6:.1f} MB")


@app.command()
def dashboard(
    workflow: WorkflowArg,
    port: Annotated[int, typer.Option("--port", min=0, max=65535, help="the port to serve on")] = 8765,
    host: Annotated[str, typer.Option("--host", help="the address to serve on; beyond the loopback every "
                                      "request needs the printed token")] = "127.0.0.1",
    sweep_results: Annotated[list[Path] | None, typer.Option("--sweep", help="a sweep's results.json to show; may repeat")] = None,
) -> None:
    """Serve the web dashboard on 127.0.0.1: the graph, live states, previews, corrections, sweeps.

    Open the printed URL: its token lets the page write corrections."""
    from .dashboard.server import DashboardServer
    from .keys import cache_dir

    server = DashboardServer(workflow, port=port, host=host, sweeps=sweep_results or (),
                             log=cache_dir() / "dashboard.log")
    _err(f"dashboard of {server.state.config.workflow.name} at {server.login_url}; press Ctrl-C to stop")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        _err("dashboard stopped")


@app.command()
def report(
    workflow: WorkflowArg,
    out: Annotated[Path, typer.Option("-o", "--output", help="the HTML file to write")] = Path("report.html"),
    set_: SetOpt = None,
) -> None:
    """Write one self-contained HTML report: graph, parameters, slices, histograms, meshes, FE results."""
    from .report import write_report

    wf = _load(workflow, set_)
    print(write_report(wf, out))


def _exit(code: int) -> None:
    """Exit with ``code``, skipping faulty native exit handlers (see ctflow._native)."""
    from ._native import leave_if_needed

    leave_if_needed(code)
    sys.exit(code)


def _main() -> int:
    try:
        code = app(standalone_mode=False)
    except CtflowError as e:
        _err(str(e))
        return e.exit_code
    except KeyboardInterrupt:
        _err("interrupted")
        return 130
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except Exception as e:  # typer/click usage errors and bugs: still one line
        # typer may bring its own copy of click (typer._click): match either by name
        names = {c.__name__ for c in type(e).__mro__ if c.__module__.endswith(("click.exceptions", "click"))}
        if "Exit" in names:
            return e.exit_code
        if "ClickException" in names:
            _err(e.format_message())
            return 2
        if "Abort" in names:
            _err("aborted")
            return 1
        if os.environ.get("CTFLOW_DEBUG"):
            raise
        _err(f"internal error: {type(e).__name__}: {e} (set CTFLOW_DEBUG=1 for the traceback)")
        return 1
    return code if isinstance(code, int) else 0


def main() -> None:
    _exit(_main())


if __name__ == "__main__":
    main()
