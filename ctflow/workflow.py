"""The Python API: ``Workflow.load(path).run()``."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from . import artifacts, graph, runner
from .config import WorkflowConfig, load_workflow
from .errors import ArtifactError, WorkflowError
from .store import Store
from .stores import open_store


class Workflow:
    """A loaded, validated workflow bound to its store.

    >>> wf = Workflow.load("workflows/quick.toml", overrides={"recon.cutoff": 0.35})  # doctest: +SKIP
    >>> wf.run().ok  # doctest: +SKIP
    True
    """

    def __init__(self, config: WorkflowConfig):
        self.config = config
        self._plans: dict[str, graph.StagePlan] | None = None

    @classmethod
    def load(cls, path: str | Path, overrides: Mapping[str, Any] | None = None, *,
             source: str = "--set") -> Workflow:
        return cls(load_workflow(path, overrides, source=source))

    @property
    def name(self) -> str:
        return self.config.workflow.name

    @property
    def stages(self) -> list[str]:
        return list(self.config.order)

    @property
    def store(self) -> Store:
        return open_store(self.config.store_url)

    def plans(self) -> dict[str, graph.StagePlan]:
        if self._plans is None:
            self._plans = graph.plan(self.config)
        return self._plans

    def key(self, stage: str) -> str:
        self._check(stage)
        return self.plans()[stage].key

    def run(self, scheduler: str | None = None, *, only: Iterable[str] = (), force: Iterable[str] = (),
            **kwargs: Any) -> runner.RunResult:
        return runner.run(self.config, scheduler=scheduler, only=only, force=force, **kwargs)

    def status(self) -> dict[str, dict[str, Any]]:
        return graph.status(self.config, self.plans())

    def explain(self, stage: str) -> list[str]:
        self._check(stage)
        return graph.explain(self.config, stage, self.plans())

    def verify(self, *, quarantine: bool = False) -> dict[str, dict[str, Any]]:
        """Check every stage's current artifact against the checksums in its meta.json.

        Returns ``{stage: {"status": "ok" | "corrupt" | "missing", "files": [...]}}``;
        with ``quarantine``, corrupt entries are moved aside so that the next run
        recomputes them.
        """
        out: dict[str, dict[str, Any]] = {}
        store = self.store
        for stage, p in self.plans().items():
            if not store.has(p.task, p.key):
                out[stage] = {"task": p.task, "key": p.key, "status": "missing", "files": []}
                continue
            bad = store.verify(p.task, p.key)
            out[stage] = {"task": p.task, "key": p.key, "status": "corrupt" if bad else "ok", "files": bad}
            if bad and quarantine:
                store.quarantine(p.task, p.key, f"ctflow verify: {', '.join(bad[:5])}")
                out[stage]["quarantined"] = True
        return out

    def meta(self, stage: str) -> dict[str, Any]:
        """The stage's ``meta.json`` for its current key."""
        self._check(stage)
        p = self.plans()[stage]
        meta = self.store.meta(p.task, p.key)
        if meta is None:
            failure = self.store.failure(p.task, p.key)
            hint = f" (its last attempt failed: {failure['error']})" if failure else ""
            raise ArtifactError(
                f"stage {stage!r} has no artifact for its current key {p.key[:12]}{hint}; "
                f"run: ctflow run {self.config.path.name} --only {stage}"
            )
        return meta

    def artifact_path(self, stage: str) -> Path:
        self.meta(stage)
        p = self.plans()[stage]
        return self.store.entry_path(p.task, p.key)

    def artifact(self, stage: str):
        """The opened artifact: a zarr group, a meshio.Mesh (or dict of them), or a dict."""
        path = self.artifact_path(stage)
        return artifacts.open_artifact(path, self.config.stages[stage].storage)

    def array(self, stage: str, name: str | None = None):
        """An array of a zarr artifact, as a dask array."""
        import dask.array as da

        group = self.artifact(stage)
        return da.from_zarr(group[name or artifacts.main_array_name(group)])

    def export(self, stage: str, out: str | Path) -> list[Path]:
        path = self.artifact_path(stage)
        out = Path(out)
        if out.name.lower().endswith(".ome.zarr"):
            return [self._export_ngff(stage, out)]
        own = self.config.stages[stage].task.exporters.get(out.suffix.lower())
        if own is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            return [Path(p) for p in own(path, out)]
        return artifacts.export_artifact(path, self.config.stages[stage].storage, Path(out),
                                         what=f"stage {stage!r}")

    def preview(self, stage: str, out: str | Path, *, name: str | None = None,
                scheduler: str | None = None) -> list[Path]:
        """Write one of the stage's task's quick looks (:attr:`Task.previews`) to ``out``.

        The stages upstream of ``stage`` are computed first (cached ones are read); the stage
        itself is not run and nothing of the preview enters the store.
        """
        self._check(stage)
        spec = self.config.stages[stage]
        previews = spec.task.previews
        if not previews:
            having = sorted(s for s, sp in self.config.stages.items() if sp.task.previews)
            raise WorkflowError(f"stage {stage!r} ({spec.task.name}) offers no preview; stages that do: "
                                f"{', '.join(having) or 'none in this workflow'}")
        name = name or next(iter(previews))
        if name not in previews:
            raise WorkflowError(f"stage {stage!r} has no preview {name!r}; it has: {', '.join(previews)}")
        upstream = sorted(set(spec.inputs.values()))
        if upstream:
            result = self.run(scheduler, only=upstream)
            if not result.ok:
                raise WorkflowError(f"the stages upstream of {stage!r} did not complete; "
                                    f"see: ctflow run {self.config.path.name} --only {stage}")
        inputs = {slot: self.artifact_path(src) for slot, src in spec.inputs.items()}
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        return [Path(p) for p in previews[name](inputs, spec.params, out)]

    def _export_ngff(self, stage: str, out: Path) -> Path:
        """An OME-Zarr (NGFF 0.5) image with its pyramid; a labelling task's stage writes the image it
        labels (:attr:`Task.labels_of`) with its labels as the image's ``labels/``."""
        spec = self.config.stages[stage]
        if spec.storage != "zarr":
            raise ArtifactError(f"{out}: stage {stage!r} makes a {spec.storage} artifact; "
                                          "only volumes export as .ome.zarr")
        group = self.artifact(stage)
        name = artifacts.main_array_name(group)
        source = spec.task.labels_of and spec.inputs.get(spec.task.labels_of)
        if not source:
            return artifacts.write_ngff(out, group[name], artifacts.image_geometry(group, name), name=stage)
        image = self.artifact(source)
        image_name = artifacts.main_array_name(image)
        return artifacts.write_ngff(out, image[image_name], artifacts.image_geometry(image, image_name),
                                    name=source, labels={stage: group[name]})

    def _check(self, stage: str) -> None:
        if stage not in self.config.stages:
            raise WorkflowError(
                f"{self.config.path.name}: no stage {stage!r}; stages are: {', '.join(self.config.order)}"
            )
