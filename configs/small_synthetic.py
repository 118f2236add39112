"""The bundled small model (monst3r_jax/assets/small_model): trained from scratch on CPU on the procedural
synthetic scenes, at the demo's resolution (64x96) and clip length (10 frames).

    # stage 1: from scratch, 120 clips (held-out loss bottoms out at ~1200 steps, then it overfits)
    nice -n 5 monst3r-jax train --config configs/small_synthetic.py --workdir /tmp/small_model_run/run
    python benchmarks/bundle_small_model.py --config configs/small_synthetic.py --workdir /tmp/small_model_run/run \
        --dest /tmp/small_model_run/stage1
    # stage 2: from stage 1's best checkpoint, 600 clips, lower LR
    nice -n 5 monst3r-jax train --config configs/small_synthetic.py:finetune --workdir /tmp/small_model_run/run2 \
        --set init=/tmp/small_model_run/stage1
    python benchmarks/bundle_small_model.py --config configs/small_synthetic.py:finetune \
        --workdir /tmp/small_model_run/run2

Choices (measured on the 2-core CPU, see BENCHMARKS.md "Bundled small model"):
- linear head at patch 16: a DPT head took ~4 min to compile and patch 8 costs ~10x per step (4x tokens);
  at 64x96 the 4x6 token grid still gives one planar patch per 16x16 block, enough for these scenes.
- 96-dim encoder/decoder, 3 blocks each (1.5 M params, ~6 MB): ~4x the 64-dim/2-block tiny config per step,
  which leaves several thousand steps in ~45 min.
- strides 1..9 over 10-frame clips: the demo's swinstride-5 graph pairs frames up to 9 apart.
- half of the training clips are room_handheld (the demo's default scene); training seeds start at 1000
  and held-out seeds at 11000, so the demo clip (seed 0) and the test pair are never seen in training.
"""

import dataclasses

from monst3r_jax.train.optim import OptimConfig
from monst3r_jax.train.train_config import CheckpointConfig, DataConfig, TrainConfig

SMALL_MODEL = dict(enc_embed_dim=96, enc_depth=3, enc_num_heads=4, dec_embed_dim=96, dec_depth=3, dec_num_heads=4,
                   patch_size=16, head_type="linear")


def get_config(arg: str | None = None) -> TrainConfig:
    """arg None: stage 1 (from scratch); 'finetune': stage 2 (needs --set init=<stage-1 model folder>)."""
    if arg not in (None, "finetune"):
        raise ValueError(f"configs/small_synthetic.py: unknown arg {arg!r}; expected none or 'finetune'")
    data = DataConfig(
        kind="synthetic",
        batch_size=8,
        resolutions=((96, 64),),  # (W, H): the demo's frames, no crop/resize
        aug_focal=None,
        aug_crop=0,
        jitter=True,
        num_workers=2,
        synth_kinds=("room_handheld", "room_orbit", "room_handheld", "street_walk"),
        synth_scenes=120,
        synth_frames=10,
        synth_hw=(64, 96),
        synth_max_stride=9,
        synth_seed=1000,
        synth_epoch_size=400,  # 50 steps per epoch at batch 8
        eval_scenes=4,  # seeds 11000..11003
        eval_size=160,
        eval_batch_size=8,
    )
    # 72 epochs x 50 steps = 3600 updates (accum 1); checkpoints and held-out eval every 4 epochs, all kept,
    # so the best one by held-out loss can be picked afterwards
    optim = OptimConfig(lr=1e-3, min_lr=1e-5, warmup_epochs=2, epochs=72, accum_iter=1, freeze="none")
    cfg = TrainConfig(
        model="tiny_linear",
        model_overrides=SMALL_MODEL,
        data=data,
        optim=optim,
        eval_every_epochs=4.0,
        ckpt=CheckpointConfig(every_epochs=4.0, keep_every_epochs=4.0),
        log_every=25,
        seed=0,
        workdir="/tmp/small_model_run/run",
    )
    if arg == "finetune":
        # 5x the clips (seeds 1000..1599, still disjoint from the held-out 11000..): the stage-1 gap between
        # training and held-out loss was overfitting to 120 clips
        tune = dataclasses.replace(optim, lr=3e-4, min_lr=1e-5, warmup_epochs=1, epochs=30)  # 1500 updates
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(data, synth_scenes=600), optim=tune,
                                  workdir="/tmp/small_model_run/run2")
    return cfg
