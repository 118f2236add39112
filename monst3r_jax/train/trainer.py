"""The training loop: data-parallel jitted steps over a device mesh, periodic held-out evaluation, orbax
checkpoints with exact resume.

    trainer = Trainer(load_config("configs/tiny_synthetic.py"), workdir="runs/tiny")
    history = trainer.fit(resume=True)

Positions are counted in loader micro-steps: global step n <-> (epoch n // len(loader), step n % len(loader)).
A checkpoint written after step n stores the state after n micro-steps (the MultiSteps accumulator included)
and the next data position, so a resumed run reproduces the remaining steps of an uninterrupted run
bit for bit (same devices, same XLA build).

Multi-host: every process builds the same Trainer (after `sharding.init_distributed`); each loads the
rank-`process_index` slice of every global batch; params are replicated and identical everywhere.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from monst3r_jax.config import model_config
from monst3r_jax.data.loader import VIEW_KEYS, LoaderConfig, PairLoader
from monst3r_jax.train import sharding as shd
from monst3r_jax.train.checkpointing import TrainCheckpointer, abstract_like
from monst3r_jax.train.logging import MetricWriter
from monst3r_jax.train.losses import masked_lower_median
from monst3r_jax.train.optim import make_optimizer
from monst3r_jax.train.step import TrainState, make_eval_step, make_train_step, model_forward, symmetrize
from monst3r_jax.train.train_config import TrainConfig, to_dict

NO_AUG = dict(aug_focal=None, aug_crop=0, jitter=False)


# ------------------------------------------------------------------------------------------------ data
def synthetic_scenes(d, n: int, seed0: int) -> list:
    from monst3r_jax.data.synthetic import make_scene

    H, W = d.synth_hw
    return [make_scene(d.synth_kinds[i % len(d.synth_kinds)], d.synth_frames, H, W, seed=seed0 + i)
            for i in range(n)]


class HostLoader:
    """This process's slice of a global-batch PairLoader (built with world_size 1 and the global batch size).

    Every global step keeps one resolution across all hosts (an SPMD array has one shape), and the global
    batch, item seeds included (default_rng([seed, epoch, step, global slot])), does not depend on the number
    of processes: an N-host run sees the same data as a 1-host run on as many devices."""

    def __init__(self, loader: PairLoader, n_proc: int = 1, rank: int = 0):
        B = loader.cfg.batch_size
        if B % n_proc:
            raise ValueError(f"global batch {B} is not divisible by the {n_proc} processes")
        self.loader, self.n_proc, self.rank, self.local_batch = loader, n_proc, rank, B // n_proc
        self.cfg = loader.cfg

    def __len__(self) -> int:
        return len(self.loader)

    def load(self, epoch: int, step: int, rows: np.ndarray) -> dict:
        if self.n_proc == 1:
            return self.loader.load_batch(epoch, step, rows)
        lo, c = self.rank * self.local_batch, self.loader.cfg
        res = tuple(c.resolutions[int(rows[0, 2])])
        items = [self.loader._item(int(rows[k, 0]), int(rows[k, 1]), res,
                                   np.random.default_rng([c.seed, epoch, step, k]))
                 for k in range(lo, lo + self.local_batch)]
        return {name: {k: np.stack([it[v][k] for it in items]) for k in VIEW_KEYS}
                for v, name in enumerate(("view1", "view2"))}

    def iterate(self, epoch: int, start_step: int = 0):
        for _, s, b in self.iterate_from(epoch, start_step, n_epochs=1):
            yield s, b

    def iterate_from(self, epoch: int, step: int = 0, n_epochs: int | None = None):
        """(epoch, step, host batch) from (epoch, step) on, loaded ahead in threads, in order."""
        c = self.loader.cfg
        with ThreadPoolExecutor(max_workers=max(1, c.num_workers)) as pool:
            def todo():
                e, s = epoch, step
                while n_epochs is None or e < epoch + n_epochs:
                    plan = self.loader.plan(e)
                    for st in range(s, len(plan)):
                        yield e, st, plan[st]
                    e, s = e + 1, 0
            work, inflight = todo(), deque()

            def submit():
                nxt = next(work, None)
                if nxt is not None:
                    inflight.append((nxt[0], nxt[1], pool.submit(self.load, *nxt)))

            for _ in range(max(1, c.prefetch)):
                submit()
            while inflight:
                e, s, fut = inflight.popleft()
                b = fut.result()
                submit()
                yield e, s, b


def build_data(cfg: TrainConfig, n_devices: int, world: int, rank: int) -> tuple[HostLoader, list[HostLoader]]:
    """(train loader, held-out loaders) over global batches of batch_size · n_devices pairs, sliced per host."""
    d = cfg.data
    base = dict(z_far=d.z_far, seed=cfg.seed, num_workers=d.num_workers, prefetch=d.prefetch)
    lcfg = LoaderConfig(batch_size=d.batch_size * n_devices, resolutions=tuple(map(tuple, d.resolutions)),
                        aug_focal=d.aug_focal, aug_crop=d.aug_crop, jitter=d.jitter, **base)
    ebs = d.eval_batch_size * n_devices
    if d.kind == "synthetic":
        from monst3r_jax.data.readers import SyntheticVideos

        strides = tuple(range(1, d.synth_max_stride + 1))
        train_ds = SyntheticVideos(synthetic_scenes(d, d.synth_scenes, d.synth_seed), strides=strides)
        train = PairLoader([(train_ds, d.synth_epoch_size)], lcfg)
        evals = []
        if d.eval_scenes > 0:
            ev_ds = SyntheticVideos(synthetic_scenes(d, d.eval_scenes, d.synth_seed + 10_000), strides=strides)
            size = max(min(len(ev_ds), d.eval_size), ebs)
            ecfg = LoaderConfig(batch_size=ebs, resolutions=(tuple(d.resolutions[0]),), **NO_AUG, **base)
            evals.append(PairLoader([(ev_ds, size)], ecfg))
    else:
        from monst3r_jax.data.mixtures import eval_mixtures, train_mixture

        train = PairLoader(train_mixture(d.roots, d.sizes or None), lcfg)
        evals = [PairLoader(mix, LoaderConfig(batch_size=ebs, resolutions=(res,), **NO_AUG, **base))
                 for mix, res in eval_mixtures(d.roots, d.eval_size)]
    return HostLoader(train, world, rank), [HostLoader(e, world, rank) for e in evals]


# ----------------------------------------------------------------------------------------------- model
def build_model(cfg: TrainConfig, seed: int):
    """(model, host params). `cfg.init` loads converted DUSt3R / MonST3R weights (training-mode config)."""
    from monst3r_jax.model.croco import AsymmetricCroCo3DStereo

    over = dict(cfg.model_overrides)
    over.update(dtype=cfg.dtype, remat=cfg.remat)
    if cfg.init:
        from monst3r_jax.io.checkpoint import load_model

        return load_model(cfg.init, inference=False, **over)
    mcfg = model_config(cfg.model, **over)
    model = AsymmetricCroCo3DStereo(mcfg)
    p = mcfg.patch_size
    img = jnp.zeros((1, 2 * p, 2 * p, 3), jnp.float32)  # parameter shapes do not depend on the image size
    ts = np.array([[2 * p, 2 * p]], np.int32)
    params = jax.jit(lambda k: model.init(k, img, img, ts, ts))(jax.random.PRNGKey(seed))["params"]
    return model, jax.tree_util.tree_map(np.asarray, params)


def depth_metrics(pred1: dict, view1: dict) -> dict:
    """AbsRel and δ<1.25 of the pred z-depth (view 1 in its own camera) after per-image median scaling."""
    z = pred1["pts3d"][..., 2]
    B = z.shape[0]
    gt = view1["depthmap"].reshape(B, -1)
    z = z.reshape(B, -1)
    valid = view1["valid_mask"].reshape(B, -1) & (gt > 0) & jnp.isfinite(gt)
    s = masked_lower_median(gt, valid) / jnp.maximum(masked_lower_median(z, valid), 1e-8)
    zs = z * s[:, None]
    g = jnp.where(valid, gt, 1.0)
    n = jnp.maximum(valid.sum(), 1)
    absrel = jnp.sum(jnp.where(valid, jnp.abs(zs - g) / g, 0.0)) / n
    ratio = jnp.maximum(zs / g, g / jnp.maximum(zs, 1e-8))
    delta = jnp.sum(jnp.where(valid, ratio < 1.25, False)) / n
    return {"depth_absrel": absrel, "depth_delta1": delta}


# ------------------------------------------------------------------------------------------- run folder
RUN_ITEMS = ("checkpoints", "logs", "config.json")  # what a training run writes into its workdir


def checkpoint_steps(workdir: str | Path) -> list[int]:
    """Steps of the checkpoints in ``workdir/checkpoints`` (orbax step folders), without opening them."""
    d = Path(workdir) / "checkpoints"
    return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit()) if d.is_dir() else []


def prepare_workdir(workdir: str | Path, resume: bool = False, overwrite: bool = False) -> None:
    """Refuse a ``workdir`` that holds checkpoints unless ``resume`` (continue) or ``overwrite`` (start over:
    its checkpoints/, logs/ and config.json are deleted; any other file in it is left alone)."""
    import shutil

    workdir = Path(workdir)
    if workdir.exists() and not workdir.is_dir():
        raise ValueError(f"--workdir {workdir} exists and is not a folder")
    steps = checkpoint_steps(workdir)
    if steps and not (resume or overwrite):
        raise FileExistsError(f"--workdir {workdir} holds checkpoints (steps {', '.join(map(str, steps[-3:]))}): "
                              "pass --resume to continue or --overwrite to start over")
    if overwrite:
        for name in RUN_ITEMS:
            p = workdir / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()


def drop_metrics_after(path: str | Path, step: int) -> int:
    """Rewrite the metrics.jsonl at ``path`` without the rows of steps > ``step`` (logged by a run after its
    last checkpoint, and logged again by the resumed run). Returns the number of rows dropped."""
    from monst3r_jax.atomic import atomic_write_text

    path = Path(path)
    if not path.is_file():
        return 0
    lines = path.read_text().splitlines(keepends=True)
    keep = [ln for ln in lines if not ln.strip() or json.loads(ln).get("step", 0) <= step]
    if len(keep) != len(lines):
        atomic_write_text(path, "".join(keep))
    return len(lines) - len(keep)


# --------------------------------------------------------------------------------------------- trainer
class Trainer:
    def __init__(self, cfg: TrainConfig, workdir: str | Path | None = None, devices=None, verbose: bool = True):
        self.cfg = cfg
        self.workdir = Path(workdir or cfg.workdir)
        self.mesh = shd.make_mesh(devices)
        self.n_devices = self.mesh.devices.size
        self.n_local = shd.local_device_count(self.mesh)
        self.is_main = jax.process_index() == 0
        self.verbose = verbose and self.is_main
        self.loader, self.eval_loaders = build_data(cfg, self.n_devices, jax.process_count(), jax.process_index())
        self.iters_per_epoch = len(self.loader)
        if self.iters_per_epoch == 0:
            raise ValueError(f"the training loader yields no batch (batch {cfg.data.batch_size} x {self.n_devices}"
                             " devices is larger than an epoch)")
        self.optim = dataclasses.replace(cfg.optim, iters_per_epoch=self.iters_per_epoch)
        self.model, params = build_model(cfg, cfg.seed)
        self.forward = model_forward(self.model)
        self.tx = make_optimizer(self.optim, params)
        repl, data = shd.replicated(self.mesh), shd.data_sharded(self.mesh)
        self._repl = repl
        opt_state = jax.jit(self.tx.init)(params)
        self.state = shd.replicate(TrainState(params, opt_state, np.int32(0)), self.mesh)
        step = make_train_step(self.forward, self.tx, alpha=cfg.alpha, jit=False)
        self._step = jax.jit(step, in_shardings=(repl, data), out_shardings=(repl, repl), donate_argnums=(0,))
        ev = make_eval_step(self.forward, alpha=cfg.alpha)

        def eval_fn(params, batch):
            m = ev(params, batch)
            v1, v2 = symmetrize(batch["view1"], batch["view2"])
            pred1, _ = self.forward(params, v1, v2, True)  # same call as inside ev: XLA dedupes it
            return {**m, **depth_metrics(pred1, v1)}

        self._eval = jax.jit(eval_fn, in_shardings=(repl, data), out_shardings=repl)
        self.rng = jax.random.key_data(jax.random.PRNGKey(cfg.seed))
        self.position = (0, 0)  # next (epoch, loader step)
        ipe = self.iters_per_epoch
        c = cfg.ckpt
        every = c.every_steps or max(1, round(c.every_epochs * ipe))
        keep = c.keep_every_steps or (round(c.keep_every_epochs * ipe) if c.keep_every_epochs else None)
        self.ckpt_every = every
        self.ckpt = TrainCheckpointer(self.workdir / "checkpoints", every, keep)
        self.eval_every = cfg.eval_every_steps or (round(cfg.eval_every_epochs * ipe) if cfg.eval_every_epochs else 0)
        self.total_steps = cfg.total_steps or round(self.optim.epochs * ipe)
        self.writer = MetricWriter(self.workdir / "logs", enabled=self.is_main, stdout=verbose)
        if self.is_main:
            self.workdir.mkdir(parents=True, exist_ok=True)
            (self.workdir / "config.json").write_text(json.dumps(to_dict(cfg), indent=1))

    # -------------------------------------------------------------------------------------- state io
    @property
    def step(self) -> int:
        return int(shd.to_host(self.state.step))

    def host_params(self):
        return shd.to_host(self.state.params)

    def meta(self) -> dict:
        return {"epoch": int(self.position[0]), "data_step": int(self.position[1]),
                "rng": np.asarray(self.rng).astype(np.uint32).tolist(), "iters_per_epoch": self.iters_per_epoch,
                "config": to_dict(self.cfg), "model": self.model.config.to_dict()}

    def save(self, force: bool = False) -> bool:
        return self.ckpt.save(self.step, self.state, self.meta(), force=force)

    def restore(self, step: int | None = None) -> int:
        state, meta = self.ckpt.restore(abstract_like(self.state, self._repl), step)
        if meta.get("iters_per_epoch") != self.iters_per_epoch:
            raise ValueError(f"checkpoint has {meta.get('iters_per_epoch')} steps per epoch, this run "
                             f"{self.iters_per_epoch}: the data/batch configuration changed")
        self.state = TrainState(*state)
        self.position = (int(meta["epoch"]), int(meta["data_step"]))
        self.rng = np.asarray(meta["rng"], np.uint32)
        return self.step

    # ------------------------------------------------------------------------------------------ eval
    def evaluate(self) -> dict:
        """Mean of make_eval_step's metrics (+ depth AbsRel / δ1) over every held-out loader's batches."""
        out = {}
        for k, loader in enumerate(self.eval_loaders):
            acc, n = {}, 0
            for _, batch in loader.iterate(0):
                m = shd.to_host(self._eval(self.state.params, shd.global_batch(batch, self.mesh)))
                for key, v in m.items():
                    acc[key] = acc.get(key, 0.0) + float(v)
                n += 1
            tag = "" if len(self.eval_loaders) == 1 else f"{k}_"
            out.update({f"{tag}{key}": v / max(n, 1) for key, v in acc.items()})
        return out

    # ------------------------------------------------------------------------------------------- fit
    def fit(self, resume: bool = False, total_steps: int | None = None) -> dict:
        """Train until `total_steps` micro-steps (default cfg's). Returns {'loss': [(step, loss)], 'eval':
        [(step, metrics)], 'steps_per_s'}."""
        if resume:
            s = self.restore() if self.ckpt.latest_step() is not None else 0
            if self.is_main:  # the rows past the checkpoint are about to be logged again
                self.writer.close()
                drop_metrics_after(self.workdir / "logs" / "metrics.jsonl", s)
                self.writer = MetricWriter(self.workdir / "logs", enabled=True, stdout=self.writer.stdout)
            if self.verbose and s:
                print(f"resumed from {self.ckpt.directory}/{s} at epoch {self.position[0]} step {self.position[1]}")
        total = self.total_steps if total_steps is None else total_steps
        hist = {"loss": [], "eval": []}
        gstep = self.step
        if gstep >= total:
            return hist | {"steps_per_s": 0.0}
        ipe = self.iters_per_epoch
        pbar = tqdm(total=total, initial=gstep, disable=not self.verbose, dynamic_ncols=True)
        stream = self.loader.iterate_from(*self.position)
        t0, n0 = None, gstep
        try:
            for epoch, s, batch in stream:
                self.state, m = self._step(self.state, shd.global_batch(batch, self.mesh))
                gstep += 1
                self.position = (epoch, s + 1) if s + 1 < ipe else (epoch + 1, 0)
                self.rng = jax.random.key_data(jax.random.fold_in(jax.random.PRNGKey(self.cfg.seed), gstep))
                m = {k: float(v) for k, v in shd.to_host(m).items()}
                if t0 is None:  # exclude the first step (compilation) from the rate
                    t0, n0 = time.perf_counter(), gstep
                hist["loss"].append((gstep, m["loss"]))
                pbar.update(1)
                pbar.set_postfix(loss=f"{m['loss']:.4f}", epoch=epoch)
                if gstep % max(1, self.cfg.log_every) == 0 or gstep == total:
                    lr = _lr_now(self.optim, gstep)
                    self.writer.write(gstep, {**m, "lr": lr, "epoch": gstep / ipe}, "train", echo=False)
                if self.eval_every and self.eval_loaders and (gstep % self.eval_every == 0 or gstep == total):
                    em = self.evaluate()
                    hist["eval"].append((gstep, em))
                    self.writer.write(gstep, em, "eval", echo=self.verbose)
                saved = False
                if gstep % self.ckpt_every == 0 or gstep >= total:
                    saved = self.ckpt.save(gstep, self.state, self.meta(), force=True)
                if saved and self.verbose:
                    tqdm.write(f"checkpoint {gstep} -> {self.ckpt.directory}")
                if gstep >= total:
                    break
        finally:
            stream.close()
            pbar.close()
            self.ckpt.wait()
        dt = time.perf_counter() - t0 if t0 is not None else 0.0
        hist["steps_per_s"] = (gstep - n0) / dt if dt > 0 else 0.0
        return hist

    def close(self):
        self.ckpt.close()
        self.writer.close()


def _lr_now(ocfg, micro_step: int) -> float:
    from monst3r_jax.train.optim import lr_at_epoch

    # the LR of the accumulation window this micro-step belongs to
    start = (micro_step - 1) // ocfg.accum_iter * ocfg.accum_iter
    return float(lr_at_epoch(ocfg, start / ocfg.iters_per_epoch))
