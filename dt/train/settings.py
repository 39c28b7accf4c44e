"""The settings of training (``train.py``'s flags): the model's size and layout
(:class:`ModelArguments`) and the Trainer defaults that suit a small Decision Transformer
(:class:`TrainingDefaults`, which ``dt.train.trainer.DTTrainingArguments`` lays over Hugging
Face's ``TrainingArguments``).

Imports only the standard library: ``train.py --help`` reads these before torch or
transformers load.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class ModelArguments:
    """Size and layout of the Decision Transformer."""

    hidden_size: int = field(default=128, metadata={"help": "Width of every token embedding."})
    n_layer: int = field(default=4, metadata={"help": "Transformer blocks."})
    n_head: int = field(default=4, metadata={"help": "Attention heads (must divide hidden_size)."})
    dropout: float | None = field(default=None, metadata={
        "help": "Dropout of embeddings and blocks. Default: 0.1 from scratch; fine-tuned from a "
                "prior, the prior's own (0 for the shipped ones: a dropout it was not trained "
                "with costs it its held-out likelihood)."})
    attn_dropout: float = field(default=0.0, metadata={
        "help": "Dropout of attention weights (non-zero values disable the fused attention "
                "kernel on CPU)."})
    context_steps: int = field(default=64, metadata={
        "help": "Steps per training window; episodes longer than this are windowed."})
    condition_on_returns: bool = field(default=True, metadata={
        "help": "Feed returns-to-go to the model (false: behaviour cloning, the baseline)."})
    init_from: str = field(default="auto", metadata={
        "help": "The prior to start from: 'auto' (default), 'none' (from scratch) or a "
                "prior's path. 'auto' takes the shipped conditional prior (priors/moses-cond, "
                "else the return-free priors/moses) when the dataset's grammar fits it and "
                "the dataset has objectives, else trains from scratch. A prior gives its "
                "weights and grammar, the objectives it shares with the dataset keeping its "
                "conditioning and the others added at zero, so that the model starts out as "
                "the prior; a path whose grammar does not fit is a one-line error."})
    return_dropout: float = field(default=0.1, metadata={
        "help": "Probability of a training sequence's return replaced by a learned null "
                "return (0: off). One model is then conditional and unconditional, as "
                "generate.py --guidance needs. Default 0.1."})
    center_returns: bool = field(default=True, metadata={
        "help": "For objectives whose return-to-go is held at the final value (terminal "
                "rewards, measured values), subtract the mean final return before scaling, so "
                "that the model's return input is centred on 0 (false: scaled only, as "
                "before this option; dense returns are never centred)."})
    objective_dropout: float = field(default=0.0, metadata={
        "help": "Probability of masking each objective of a training sequence on its own "
                "(STGG+-style), so that the model conditions on any subset of its objectives: "
                "how a conditional prior is trained (priors/train_moses_cond.sh uses 0.5, "
                "which makes every subset equally likely). Default 0."})
    return_lr_scale: float | None = field(default=None, metadata={
        "help": "Learning-rate multiplier of the return embedding (and null return), to let a "
                "fine-tuned prior's new return input learn faster than its trunk. Default: 1, "
                "but 20 when fine-tuning at the default learning rate and the dataset has an "
                "objective the prior does not condition on (its return weights start at zero: "
                "they learn at 6e-4, the trunk at 3e-5)."})
    top_fraction: float = field(default=1.0, metadata={
        "help": "Train on this best fraction of the training trajectories (0 < f <= 1; 0.1: "
                "the top 10%%). Ranked by the mean over objectives of return / p95, each in "
                "its own direction (lower SA counts as better). 0.1 with "
                "--condition_on_returns false is behaviour cloning on the top 10%% (the "
                "quality bench's BC)."})


@dataclass
class TrainingDefaults:
    """Training (Hugging Face TrainingArguments, with defaults for a small model on CPUs)"""

    output_dir: str = field(default="runs/default", metadata={"help": "Where the model goes."})
    learning_rate: float | None = field(default=None, metadata={
        "help": "Peak AdamW learning rate. Default: 6e-4 from scratch, 3e-5 fine-tuned from a "
                "prior (a larger peak undoes what the prior learned; see docs/priors.md)."})
    weight_decay: float = field(default=0.1, metadata={"help": "AdamW weight decay."})
    warmup_steps: float = field(default=0.05, metadata={"help": "Warm-up steps (or fraction)."})
    lr_scheduler_type: str = field(default="cosine", metadata={"help": "Learning-rate schedule."})
    per_device_train_batch_size: int = field(default=64, metadata={"help": "Batch per device."})
    per_device_eval_batch_size: int = field(default=128, metadata={"help": "Eval batch."})
    max_steps: int = field(default=1200, metadata={
        "help": "Optimiser steps (overrides epochs). The default is the main job's budget "
                "(see docs/levers.md)."})
    eval_strategy: str = field(default="steps", metadata={"help": "When to evaluate."})
    eval_steps: float = field(default=300, metadata={"help": "Evaluate every N steps."})
    save_steps: float = field(default=300, metadata={"help": "Checkpoint every N steps."})
    save_total_limit: int | None = field(default=2, metadata={"help": "Checkpoints kept."})
    logging_steps: float = field(default=25, metadata={"help": "Log every N steps."})
    train_sampling_strategy: str = field(default="group_by_length", metadata={
        "help": "'group_by_length' batches episodes of similar length (less padding).",
        "choices": ["random", "sequential", "group_by_length", "batch_rebalance"]})
    max_grad_norm: float = field(default=1.0, metadata={"help": "Gradient clipping."})
    dataloader_pin_memory: bool = field(default=False, metadata={
        "help": "Pin host memory (only useful with a GPU)."})
    seed: int = field(default=42, metadata={
        "help": "Seed of the weights, the batches and dropout."})
    resume_from_checkpoint: str | None = field(default=None, metadata={
        "help": "Go on from this checkpoint directory; 'last': the newest checkpoint-N in "
                "--output_dir (as an interrupted run leaves it)."})
    overwrite_output_dir: bool = field(default=False, metadata={
        "help": "Train into an existing --output_dir that is not a molDT run directory. "
                "Its config.json and other files of the names a run writes are replaced."})
