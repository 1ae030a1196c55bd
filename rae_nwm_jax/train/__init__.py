"""Sharded, resumable, multi-host training of the world model.

``state`` (TrainState) -> ``optim`` (AdamW, EMA) -> ``step`` (one pure update) -> ``sharding`` (mesh,
fsdp rules, jit) -> ``checkpoint`` (orbax) -> ``loop`` (``train(config, workdir)``), with
``distributed`` for multi-host start-up and ``metrics`` for JSONL / TensorBoard output.
"""
