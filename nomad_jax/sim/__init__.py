"""MiniWorld-based simulator: procedural floors, a differential-drive robot, an expert, data collection
and closed-loop exploration / navigation benchmarks. Importing this package loads no GL; `world` does."""

TRAIN_SEEDS = range(0, 100_000)  # worlds for data collection
TEST_SEEDS = range(1_000_000, 1_100_000)  # unseen worlds for benchmarks
