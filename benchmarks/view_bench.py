"""How the observer learner reads an iteration's frame stacks from the store actor on Ray, for its
predictions: `StoreReplayView` reading each record once and stacking in the learner, against the
same view asking the store for whole stacks per key (what it did before; `WholeStacksView`).

    python benchmarks/view_bench.py [--records 4096] [--repeats 5]

Both read the same keys (an iteration's worth: 2048 transitions of 4 interleaved workers, about 2100
distinct records) from a ReplayActor in another process; medians of alternating repeats.
"""

from __future__ import annotations

import argparse
import statistics
import time

import ray

from benchmarks.replay_bench import make_records
from services.actors import RemoteStore, ReplayActor
from services.store_view import StoreReplayView


class WholeStacksView(StoreReplayView):
    """The baseline: every key's whole stack from the store, older frames sent again for each row."""

    def _read_stacks(self, wanted, stack):
        batch = self.store.get_stacks(wanted, stack)
        return batch.stacks, batch.states


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--records", type=int, default=4096)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    ray.init(num_cpus=2, include_dashboard=False, configure_logging=False, log_to_driver=False)
    try:
        records = make_records("bench", args.records, 64)
        store = RemoteStore(ReplayActor.remote(args.records, "bench"))
        for start in range(0, len(records), 256):
            store.put(records[start:start + 256])
        keys = [r.key for r in records[-2100:]]
        times: dict[type, list[float]] = {WholeStacksView: [], StoreReplayView: []}
        for _ in range(args.repeats):
            for kind, spent in times.items():
                view = kind(store, 3)
                t = time.perf_counter()
                view.stacks(view.register(keys), 3)
                spent.append(time.perf_counter() - t)
        # Each read takes either about 50 ms or about 200 ms here, for both views alike (stalls in
        # Ray's transfer of the result): the median moves with how many stalls each drew, the
        # minimum is the read itself. Both are printed, and every run.
        for name, pick in (("median", statistics.median), ("minimum", min)):
            a, b = (pick(times[k]) for k in (WholeStacksView, StoreReplayView))
            print(f"{len(keys)} stacks of 3 64x64 frames from a ReplayActor, {name} of {args.repeats}:")
            print(f"  whole stacks from the store (before)    {a * 1000:8.1f} ms")
            print(f"  records once, stacked in the learner    {b * 1000:8.1f} ms")
            print(f"  speed-up                                {a / b:8.2f}x")
        for kind, spent in times.items():
            print(f"  {kind.__name__} runs (ms): {[round(x * 1000) for x in spent]}")
    finally:
        ray.shutdown()


if __name__ == "__main__":
    main()
