"""`python -m studies NAME [args]`: run one study's own main(argv); without NAME, list them."""

from __future__ import annotations

import importlib
import sys

from studies import STUDY_MODULES


def listing() -> str:
    return "studies (python -m studies NAME --help for a study's options):\n" + "\n".join(
        f"  {name:<16} {line}" for name, (_, line) in STUDY_MODULES.items()
    )


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(listing())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in STUDY_MODULES:
        print(f"python -m studies: error: unknown study {name!r}; choose from {', '.join(STUDY_MODULES)}", file=sys.stderr)
        return 2
    # the study's argparse names itself after sys.argv[0]: make its usage line the command that ran it
    sys.argv = [f"python -m studies {name}", *rest]
    result = importlib.import_module(STUDY_MODULES[name][0]).main(rest)
    return result if isinstance(result, int) else 0  # some mains return their report (a dict) for the tests


if __name__ == "__main__":
    sys.exit(main())
