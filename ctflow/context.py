"""What a task's ``run`` function receives: its parameters, inputs and output.

A stage writes its artifact into ``ctx.path`` (a temporary entry that the
engine commits afterwards) through the helpers here, and computes dask
collections only through :meth:`StageContext.compute`, which runs them on the
same scheduler as the stage itself without deadlocking (on a dask cluster the
stage's own thread leaves the worker pool while its chunks run), and reports
chunk progress.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import artifacts
from .errors import ArtifactError, StageError


@dataclass
class InputArtifact:
    """One upstream artifact, as a stage sees it."""

    slot: str
    stage: str
    task: str
    key: str
    kind: str
    path: Path
    meta: dict[str, Any]

    @property
    def storage(self) -> str:
        return self.kind.split("/")[0]

    def ancestors(self):
        """This artifact and every artifact upstream of it, nearest first.

        Walks the ``inputs`` recorded in each entry's meta.json, so a stage can
        reach, say, the scan that its volume came from without a slot for it.
        """
        from .stores import open_store

        store = open_store(self.path.parent.parent)
        seen: set[str] = set()
        todo = [self]
        while todo:
            art = todo.pop(0)
            ident = f"{art.task}/{art.key}"
            if ident in seen:
                continue
            seen.add(ident)
            yield art
            for slot, ref in art.meta.get("inputs", {}).items():
                task, _, key = ref.partition("/")
                meta = store.meta(task, key)
                if meta is None:
                    continue
                todo.append(InputArtifact(slot=slot, stage=meta.get("stage", "?"), task=task, key=key,
                                          kind=meta.get("kind", ""), path=store.entry_path(task, key),
                                          meta=meta))

    def find_upstream(self, kind: str):
        """The nearest artifact (this one included) whose kind fits ``kind``, or None."""
        for art in self.ancestors():
            if artifacts.kind_fits(art.kind, kind):
                return art
        return None

    def open(self):
        """The opened artifact (see :func:`ctflow.artifacts.open_artifact`)."""
        return artifacts.open_artifact(self.path, self.storage)

    def group(self):
        """The upstream zarr group, read-only."""
        return artifacts.open_zarr(self.path)

    def array(self, name: str | None = None):
        """One array of the upstream zarr group as a dask array, chunked as stored."""
        import dask.array as da

        group = self.group()
        name = name or artifacts.main_array_name(group)
        try:
            arr = group[name]
        except KeyError as e:
            raise ArtifactError(
                f"stage {self.stage!r}: its artifact has no array {name!r}; "
                f"it has: {', '.join(sorted(group.array_keys()))}"
            ) from e
        return da.from_zarr(arr)


def _dotted(params: Any, key: str) -> tuple[bool, Any]:
    """``(True, value)`` of a dotted key inside a parameter model, or ``(False, None)``."""
    value = params
    for part in key.split("."):
        if isinstance(value, Mapping) and part in value:
            value = value[part]
        elif hasattr(value, part):
            value = getattr(value, part)
        else:
            return False, None
    return True, value


def _short(value: Any, limit: int = 60) -> str:
    """A parameter's value as it reads in TOML, cut at ``limit`` characters."""
    import json

    if hasattr(value, "model_dump"):
        value = value.model_dump(exclude_none=True)
    try:
        text = json.dumps(value, default=str) if not isinstance(value, str) else repr(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _block_slices(chunks: Sequence[Sequence[int]]) -> list[tuple[slice, ...]]:
    edges = []
    for c in chunks:
        starts = list(itertools.accumulate((0, *c)))
        edges.append([slice(a, b) for a, b in itertools.pairwise(starts)])
    return list(itertools.product(*edges))


def _write_block(path: str, block, region: tuple[slice, ...]) -> int:
    import numpy as np
    import zarr

    arr = zarr.open_array(path, mode="r+")
    arr[region] = np.asarray(block, dtype=arr.dtype)
    return int(np.prod([s.stop - s.start for s in region]))


@dataclass
class StageContext:
    """The stage's view of the world while it runs."""

    stage: str
    task: str
    key: str
    params: Any
    path: Path
    inputs: dict[str, InputArtifact]
    chunks: tuple[int, ...]
    scheduler: str  # "distributed" | "threads" | "sync"
    workflow_dir: Path
    run_id: str = ""
    #: the workflow file the stage comes from (its name starts every :meth:`fail` message)
    workflow_file: str = ""
    metrics: dict[str, Any] = field(default_factory=dict)
    _store: Any = None
    _group: Any = None
    _last_progress: float = 0.0

    # ------------------------------------------------------------ errors

    def fail(self, message: str, *, key: str | None = None) -> StageError:
        """The error to raise when the stage cannot go on: one line naming file, stage and key.

        ``key`` is the dotted parameter at fault (``"beam_hardening.coefficients"``); its
        value is shown when the parameters hold it. ``message`` says what is wrong and
        what would be accepted.

        >>> ctx.fail("needs a parallel-beam scan; use 'fbp'", key="algorithm")  # doctest: +SKIP
        StageError("quick.toml: stage 'recon' (reconstruct): stages.recon.algorithm = 'gridrec': needs ...")
        """
        where = f"{Path(self.workflow_file).name or 'the workflow file'}: stage {self.stage!r} ({self.task})"
        if key is not None:
            where += f": stages.{self.stage}.{key}"
            found, value = _dotted(self.params, key)
            if found:
                where += f" = {_short(value)}"
        return StageError(f"{where}: {message}")

    # ------------------------------------------------------------ progress

    def progress(self, done: int, total: int, label: str = "chunks", *, force: bool = False) -> None:
        """Report ``done`` of ``total`` units of work (shown on the CLI's progress bar)."""
        now = time.monotonic()
        if self._store is None or (not force and done < total and now - self._last_progress < 0.25):
            return
        self._last_progress = now
        self._store.write_progress(self.run_id, self.stage, {
            "stage": self.stage, "done": done, "total": total, "label": label, "time": time.time(),
        })

    # ------------------------------------------------------------ compute

    def compute(self, collections: Sequence[Any], *, label: str = "chunks") -> list[Any]:
        """Compute dask collections on the stage's scheduler; one result each."""
        import dask

        collections = list(collections)
        total = len(collections)
        if total == 0:
            return []
        self.progress(0, total, label, force=True)
        if self.scheduler == "distributed":
            from distributed import as_completed, worker_client

            with worker_client(separate_thread=True) as client:
                futures = client.compute(collections)
                where = {}
                for i, f in enumerate(futures):
                    where.setdefault(f.key, []).append(i)
                results: list[Any] = [None] * total
                done = 0
                for f in as_completed(futures):
                    value = f.result()
                    for i in where.pop(f.key, []):
                        results[i] = value
                        done += 1
                    self.progress(done, total, label)
                    f.release()
            self.progress(total, total, label, force=True)
            return results
        from dask.callbacks import Callback

        targets = {str(k) for c in collections if hasattr(c, "__dask_keys__") for k in c.__dask_keys__()}
        counter = {"n": 0}

        def posttask(key, result, dsk, state, worker_id):
            if str(key) in targets:
                counter["n"] += 1
                self.progress(min(counter["n"], total), total, label)

        with Callback(posttask=posttask):
            results = list(dask.compute(*collections, scheduler=self.scheduler))
        self.progress(total, total, label, force=True)
        return results

    # ------------------------------------------------------------ zarr output

    def group(self):
        """The output zarr group (zarr v3), created on first use."""
        if self._group is None:
            import zarr

            self._group = zarr.open_group(str(self.path / artifacts.ZARR_DIR), mode="a", zarr_format=3)
        return self._group

    def default_chunks(self, shape: Sequence[int]) -> tuple[int, ...]:
        """The workflow's chunk shape fitted to ``shape`` (trailing axes match)."""
        from .artifacts import fit_chunks

        return fit_chunks(tuple(self.chunks), tuple(shape))

    def write_array(
        self,
        name: str,
        data: Any,
        *,
        chunks: Sequence[int] | None = None,
        dtype: Any = None,
        attrs: Mapping[str, Any] | None = None,
        image: Mapping[str, Any] | None = None,
        main: bool = False,
        label: str | None = None,
    ):
        """Write a NumPy or dask array into the output group, chunk-parallel.

        ``image``: keyword arguments of :func:`ctflow.artifacts.ngff_multiscale`
        (``axes``, ``scale``, ``translation``, ``unit``), which make the array an
        NGFF image of its parent group. ``main`` marks the group's main array.
        """
        import dask.array as da
        import numpy as np

        group = self.group()
        if "/" in name:
            parent_name, _, leaf = name.rpartition("/")
            parent = group.require_group(parent_name)
        else:
            parent, leaf = group, name
        if not isinstance(data, da.Array):
            data = np.asarray(data)
        dtype = np.dtype(dtype or data.dtype)
        zchunks = tuple(chunks) if chunks is not None else self.default_chunks(data.shape)
        zchunks = tuple(max(1, min(int(c), int(s))) for c, s in zip(zchunks, data.shape, strict=True)) if data.ndim else ()
        names = tuple(image["axes"]) if image is not None and len(image["axes"]) == data.ndim else None
        arr = parent.create_array(leaf, shape=data.shape, chunks=zchunks or None, dtype=dtype,
                                  fill_value=0, overwrite=True, dimension_names=names)
        if attrs:
            arr.attrs.update(dict(attrs))
        if isinstance(data, np.ndarray):
            arr[...] = data.astype(dtype, copy=False)
        else:
            data = data.astype(dtype).rechunk(zchunks)
            path = str(self.path / artifacts.ZARR_DIR / name)
            from dask import delayed

            blocks = data.to_delayed().ravel()
            regions = _block_slices(data.chunks)
            writes = [delayed(_write_block, pure=False)(path, b, r) for b, r in zip(blocks, regions, strict=True)]
            self.compute(writes, label=label or name)
        if image is not None:
            ome = dict(parent.attrs).get("ome", {"version": "0.5", "multiscales": []})
            ms = [m for m in ome.get("multiscales", []) if m["datasets"][0]["path"] != leaf]
            ms.append(artifacts.ngff_multiscale(leaf, **image))
            ome["multiscales"] = ms
            parent.attrs["ome"] = ome
        if main:
            info = dict(group.attrs).get("ctflow", {})
            info["main"] = name
            group.attrs["ctflow"] = info
        return arr

    # ------------------------------------------------------------ other kinds

    def write_meshes(self, meshes: Mapping[str, Any], sidecar: Mapping[str, Any] | None = None,
                     *, ext: str = ".ply") -> None:
        """Write meshio meshes, one file each, with a JSON sidecar."""
        artifacts.write_meshes(self.path, meshes, sidecar or {}, ext=ext)

    def write_table(self, table: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> None:
        """Write a table: a list of rows or a JSON document with a ``rows`` list."""
        artifacts.write_table(self.path, table)

    def input(self, slot: str | None = None) -> InputArtifact:
        """The artifact in ``slot`` (the only one when there is one slot)."""
        if slot is None:
            if len(self.inputs) != 1:
                raise ArtifactError(f"stage {self.stage!r}: name a slot; it has {', '.join(self.inputs)}")
            return next(iter(self.inputs.values()))
        return self.inputs[slot]
