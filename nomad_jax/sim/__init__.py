"""MiniWorld-based simulator: procedural floors, a differential-drive robot, an expert, data collection
and closed-loop exploration / navigation benchmarks. Importing this package loads no GL; `world` does.

The world seeds, in one place: training data comes from `TRAIN_SEEDS`; `TEST_SEEDS` are unseen worlds,
the first `BENCHMARK_WORLDS` of them the benchmarks' blocks (`sim.benchmark`) and the rest the test
splits of generated datasets (`dataset_test_world`). A test split's episodes are numbered from
`TEST_EPISODE_IDS` on, so they never share an id (or an expert's seed) with a training episode."""

TRAIN_SEEDS = range(0, 100_000)
TEST_SEEDS = range(1_000_000, 1_100_000)
BENCHMARK_WORLDS = 50_000
DATASET_TEST_WORLDS = len(TEST_SEEDS) - BENCHMARK_WORLDS
TEST_EPISODE_IDS = 10**6


def dataset_test_world(i: int) -> int:
    """World i of the generated datasets' test splits (unseen, disjoint from the benchmarks')."""
    return TEST_SEEDS[BENCHMARK_WORLDS + i % DATASET_TEST_WORLDS]


def episode_id(split: str, k: int) -> int:
    """The id of episode k of a split ("train" or "test")."""
    return k + (0 if split == "train" else TEST_EPISODE_IDS)


def held_out(n: int, given: int | None, per: int) -> int:
    """A test split's size: `given`, or where the caller does not say, one in `per` of `n` (at least 1)."""
    return max(1, n // per) if given is None else given
