"""``python -m dexjax.train --env.task pointer --train.num-envs 64 ...`` (``make train``).

Every field of ``dexjax.Config`` is a flag (``--section.field value``); ``--help`` lists them
with their documentation. The default trains HVAT-SAC on the reach task at CPU-sized settings.
"""

from __future__ import annotations

import sys

from dexjax.config import from_cli


def main(argv: list[str] | None = None) -> int:
    try:
        cfg = from_cli(argv)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from dexjax.train.loop import train

    result = train(cfg)
    last = result.history[-1] if result.history else {}
    print(f"run folder: {result.run_dir}")
    print(f"final eval return {last.get('eval/return', float('nan')):.2f} "
          f"(random policy {result.random_return:.2f}) after {last.get('env_steps', 0)} env steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
