"""The names inside a run directory (`psr train ... --out RUN_DIR`), one place for the programs that write
it (`psr train`) and those that read it (`psr eval`, `psr demo`, `psr reproduce`, bench/).

    RUN_DIR/config.json          the resolved TrainConfig (psr_train.run, before the first step)
    RUN_DIR/norm_stats/<task>/   the dataset's per-task norm stats (openpi's layout)
    RUN_DIR/tokenizer.model      the SentencePiece model the prompts were tokenized with
    RUN_DIR/checkpoints/<step>/  the resumable training state (psr_train.checkpoints)
    RUN_DIR/metrics.jsonl        one row per logged step and per held-out evaluation (psr_train.logs)
    RUN_DIR/tb/                  TensorBoard events of the same scalars
    RUN_DIR/pi05_params/         a seed-drawn pi0.5 (psr_train.pi05_source; `sim` presets)
    RUN_DIR/psr_params/          Stage 1's trained encoder + decoder, which Stage 2's --init reads
    RUN_DIR/policy/              Stage 2's served policy (psr_train.policy: its own layout inside)
    RUN_DIR/result.json          the run's summary (final metrics, held-out evaluation, outputs)
"""

CONFIG = "config.json"
NORM_STATS = "norm_stats"
TOKENIZER = "tokenizer.model"
CHECKPOINTS = "checkpoints"
METRICS = "metrics.jsonl"
TENSORBOARD = "tb"
PI05_PARAMS = "pi05_params"
PSR_PARAMS = "psr_params"
POLICY = "policy"
RESULT = "result.json"
