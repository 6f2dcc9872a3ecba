"""The figures of a ``mavquad fly``, drawn by the same process after it has let the flight go.

``mavquad fly`` run as a command (not ``cli.main([...])`` called from Python) writes its flight
record and the truth record to a temporary directory and then replaces itself with this module
(``os.execv``: same process id, same stdout/stderr, exit code passed on). Why: matplotlib and
the drawing take ~45 MB, the flight's interpreter (pymavlink's dialect, the link, the tlog's
read-back) ~71 MB; in one image they added up to ~115 MB of peak RSS against a real autopilot,
over the 100 MB a companion computer is given (issue 25). The kernel keeps a process's peak RSS
across exec, so what ``wait4`` reports is still the whole command's peak, now the larger of the
two images instead of their sum.

    python -m mavquad._figures_process INPUT_DIR FIGURES_DIR EXIT_CODE

Only numpy, matplotlib and the record are imported here; INPUT_DIR is removed in every case.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

RECORD, TRUTH = "record.npz", "truth.npz"


def save_inputs(record, truth, input_dir: Path) -> None:
    """Write what :func:`main` draws from: the records' arrays and the meta the figures read."""
    from mavquad.record import FlightRecord

    for rec, name in ((record, RECORD), (truth, TRUTH)):
        if rec is not None:
            meta = {k: str(rec.meta[k]) for k in ("controller", "wind") if rec.meta.get(k)}
            FlightRecord(**{k: getattr(rec, k) for k in FlightRecord.ARRAYS}, meta=meta).save_npz(input_dir / name)


def main(argv=None) -> int:
    input_dir, figures_dir, code = (argv if argv is not None else sys.argv[1:])
    input_dir, code = Path(input_dir), int(code)
    try:
        from mavquad.plots import write_figures
        from mavquad.record import FlightRecord

        record = FlightRecord.load_npz(input_dir / RECORD)
        truth = FlightRecord.load_npz(input_dir / TRUTH) if (input_dir / TRUTH).exists() else None
        write_figures(record, figures_dir, truth=truth)
    except OSError as e:  # the flight's outcome stands: its code is kept, as in the in-process path
        print(f"mavquad fly: could not write the figures to {figures_dir}: {e.strerror or e}", file=sys.stderr)
    except KeyboardInterrupt:
        print("mavquad fly: interrupted while drawing the figures (the flight's outputs are written)",
              file=sys.stderr)
        return 130
    finally:
        shutil.rmtree(input_dir, ignore_errors=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
