"""The learning service's logic, independent of the bus: one method per RPC (see api.py).

``main.py`` wires these methods to queryables; tests can call them directly. Loaded models are cached
per (model_id, version) with their GMR caches, so a ``predict`` after the first costs only the query.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from services.learning import api, pipeline
from services.learning.demos import DemonstrationSet
from services.learning.metrics import correlation
from services.learning.model_io import LearnedModel
from services.learning.preprocess import PreprocessConfig, prepare_trial
from services.learning.store import LearningStore, ModelRow, check_id
from shared.errors import NotFound, ValidationFailed
from shared.messages import ModelEvent

UNORDERED_DEFAULTS = {"smoothing": "none", "remove_still": False, "n_samples": None, "time_channel": None}


class LearningService:
    """Demonstrations in, models out; ``publish`` receives a ModelEvent whenever a model changes."""

    def __init__(self, root: Path, publish: Callable[[ModelEvent], None] | None = None) -> None:
        self.store = LearningStore(root)
        self._publish = publish or (lambda ev: None)
        self._cache: dict[tuple[str, int], LearnedModel] = {}
        self._lock = threading.Lock()

    def close(self) -> None:
        self.store.close()

    # ------------------------------------------------------------------------------ helpers

    def _info(self, row: ModelRow, model: LearnedModel) -> api.ModelInfo:
        t = model.training
        return api.ModelInfo(model_id=row.model_id, version=row.version, task=row.task,
                             n_components=model.gmm.n_components, dims=model.dims, inputs=model.inputs,
                             outputs=model.outputs, n_samples=int(t.get("n_samples", 0)),
                             n_trials=int(t.get("n_trials", 0)), subjects=list(t.get("subjects", [])),
                             log_likelihood=t.get("log_likelihood"), created_ns=row.created_ns)

    def _model(self, row: ModelRow) -> LearnedModel:
        key = (row.model_id, row.version)
        with self._lock:
            m = self._cache.get(key)
        if m is None:
            m = self.store.load_model(row)
            with self._lock:
                self._cache[key] = m
        return m

    def _event(self, row: ModelRow, model: LearnedModel, update_s: float | None = None) -> None:
        self._publish(ModelEvent(model_id=row.model_id, event="created" if row.version == 1 else "updated",
                                 n_components=model.gmm.n_components, dims=model.dims,
                                 n_samples=int(model.training.get("n_samples", 0)), update_s=update_s))

    # ------------------------------------------------------------------------------ RPCs

    def add_demonstration(self, req: api.AddDemonstrationRequest) -> api.AddDemonstrationReply:
        check_id(req.task, "task name")
        data = np.asarray(req.data, dtype=np.float64)
        if data.ndim != 2 or data.shape[1] != len(req.channels):
            raise ValidationFailed(f"expected data of shape (T, {len(req.channels)}) for channels {req.channels}, "
                                   f"got {data.shape}")
        demo = DemonstrationSet([data], [req.subject], list(req.channels), list(req.units), req.rate_hz, req.task,
                                dict(req.meta))
        existing = self.store.demonstrations(req.task)
        if existing and existing[0].channels != demo.channels:
            raise ValidationFailed(f"task {req.task!r} has channels {existing[0].channels}, got {demo.channels}")
        row = self.store.add_demonstration(demo)
        return api.AddDemonstrationReply(demo_id=row.id, task=row.task, n_samples=row.n_samples,
                                         n_task_demos=len(existing) + 1)

    def fit(self, req: api.FitRequest) -> api.FitReply:
        model_id = check_id(req.model_id or req.task)
        rows = self.store.demonstrations(req.task)
        if req.subjects is not None:
            rows = [r for r in rows if r.subject in set(req.subjects)]
        if not rows:
            raise NotFound(f"no demonstrations stored for task {req.task!r}"
                           + (f" and subjects {req.subjects}" if req.subjects else ""), task=req.task)
        if req.k_max < req.k_min:
            raise ValidationFailed(f"expected k_min <= k_max, got {req.k_min} > {req.k_max}")
        unknown = set(req.preprocess) - set(PreprocessConfig.__dataclass_fields__)
        if unknown:
            raise ValidationFailed(f"unknown preprocess settings {sorted(unknown)}; expected some of "
                                   f"{sorted(PreprocessConfig.__dataclass_fields__)}")
        demos = self.store.load_demonstrations(rows)
        settings = dict(req.preprocess)
        if demos.rate_hz is None:  # unordered samples (e.g. winding, Eq. 18): no time axis to smooth along
            settings = {**UNORDERED_DEFAULTS, **settings}
        pre = PreprocessConfig.from_dict(settings)
        cfg = pipeline.TrainConfig(preprocess=pre, inputs=req.inputs, outputs=req.outputs,
                                   n_components=req.n_components, k_min=req.k_min, k_max=req.k_max,
                                   criterion=req.criterion, cov_mode=req.cov_mode, seed=req.seed)
        try:
            model = pipeline.train(demos, cfg)
        except TypeError as exc:  # a preprocess value of the wrong type
            raise ValidationFailed(f"bad preprocess settings: {exc}") from exc
        row = self.store.save_model(model_id, req.task, model, [r.id for r in rows])
        with self._lock:
            self._cache[(row.model_id, row.version)] = model
        self._event(row, model)
        return api.FitReply(model=self._info(row, model), fit_s=float(model.training["fit_s"]),
                            selection=model.training.get("selection", {}))

    def update(self, req: api.UpdateRequest) -> api.UpdateReply:
        row = self.store.model_row(check_id(req.model_id))
        model = self._model(row)
        if req.demo_ids is not None:
            if not req.demo_ids:
                raise ValidationFailed("expected at least one demo_id")
            rows = [self.store.demonstration(i) for i in req.demo_ids]
        else:
            seen = set(row.demo_ids)
            rows = [r for r in self.store.demonstrations(row.task) if r.id not in seen]
            if not rows:
                raise ValidationFailed(f"no new demonstrations for task {row.task!r} since model "
                                       f"{row.model_id!r} v{row.version}; add some or give demo_ids")
        new_model, res = pipeline.update(model, self.store.load_demonstrations(rows), method=req.method, n=req.n,
                                         seed=req.seed)
        new_row = self.store.save_model(row.model_id, row.task, new_model, row.demo_ids + [r.id for r in rows])
        with self._lock:
            self._cache[(new_row.model_id, new_row.version)] = new_model
        self._event(new_row, new_model, res.elapsed_s)
        return api.UpdateReply(model=self._info(new_row, new_model), method=res.method, alpha=res.alpha, n1=res.n1,
                               n2=res.n2, n_iter=res.n_iter, update_s=res.elapsed_s)

    def predict(self, req: api.PredictRequest) -> api.PredictReply:
        row = self.store.model_row(check_id(req.model_id), req.version)
        model = self._model(row)
        if req.inputs is None and req.outputs is None and req.cov_mode is None:
            gmr, ins, outs = model.regressor(), model.inputs, model.outputs
        else:
            ins = req.inputs or model.inputs
            outs = req.outputs or [d for d in model.dims if d not in ins]
            gmr = model.regressor(ins, outs, req.cov_mode)
        x = np.asarray(req.x, dtype=np.float64)
        if x.ndim == 1:
            x = x.reshape(1, -1) if x.size == gmr.n_in else x.reshape(-1, 1) if gmr.n_in == 1 else x
        if x.ndim != 2 or x.shape[1] != gmr.n_in:
            raise ValidationFailed(f"expected x of shape (M, {gmr.n_in}) for inputs {ins}, got {np.shape(req.x)}")
        fin, fout = model.factors(ins), model.factors(outs)
        mean, cov = gmr.predict(x / fin, return_cov=req.return_cov)
        mean = mean * fout
        if cov is not None:
            cov = cov * np.outer(fout, fout)[None]
        return api.PredictReply(model_id=row.model_id, version=row.version, inputs=ins, outputs=outs, mean=mean,
                                cov=cov)

    def reproduce(self, req: api.ReproduceRequest) -> api.ReproduceReply:
        row = self.store.model_row(check_id(req.model_id), req.version)
        model = self._model(row)
        data = np.asarray(req.data, dtype=np.float64)
        if data.ndim != 2 or data.shape[1] != len(req.channels) or data.shape[0] < 4:
            raise ValidationFailed(f"expected data of shape (n >= 4, {len(req.channels)}) for channels "
                                   f"{req.channels}, got {data.shape}")
        missing = [c for c in req.channels if c not in model.outputs]
        if missing:
            raise ValidationFailed(f"the {row.model_id} model outputs {model.outputs}, expected the channels "
                                   f"{req.channels} (missing {missing})")
        trial, _ = prepare_trial(data, req.rate_hz, model.preprocess)  # as the model's demonstrations were
        pred = self.predict(api.PredictRequest(model_id=row.model_id, version=row.version,
                                               x=np.linspace(0.0, 1.0, trial.shape[0])[:, None], return_cov=False))
        mean = np.asarray(pred.mean)[:, [pred.outputs.index(c) for c in req.channels]]
        r = np.asarray(correlation(trial, mean), dtype=float)
        w = trial.var(axis=0)  # channels that hardly move carry mostly noise: weight by how much each moves
        weighted = float(np.sum(w * r) / np.sum(w)) if np.sum(w) > 0 else float(np.mean(r))
        return api.ReproduceReply(model_id=row.model_id, version=row.version, channels=list(req.channels),
                                  trial=trial, mean=mean, correlation=r.tolist(), correlation_weighted=weighted)

    def list_models(self, req: api.ListModelsRequest) -> api.ListModelsReply:
        return api.ListModelsReply(models=[self._info(r, self._model(r)) for r in self.store.latest_models(req.task)])

    def get_model(self, req: api.GetModelRequest) -> api.GetModelReply:
        row = self.store.model_row(check_id(req.model_id), req.version)
        m = self._model(row)
        meta = {"preprocess": m.preprocess.to_dict(), "normalise": m.normalise, "cov_mode": m.cov_mode,
                "training": _jsonable(m.training), "demo_ids": row.demo_ids}
        return api.GetModelReply(model=self._info(row, m), weights=m.gmm.weights, means=m.gmm.means,
                                 covariances=m.gmm.covariances, meta=meta)


def _jsonable(obj: object) -> object:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.generic,)):
        return obj.item()
    return obj
