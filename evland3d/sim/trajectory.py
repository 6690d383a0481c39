"""``trajectory.csv``: the simulated vehicle's state after every physics step, written by ``simulate`` and ``sitl``.

Columns (docs/design.md "Contract: outputs", docs/simulator.md): ``time_s``;
``x_m, y_m, z_m`` and ``vx_mps, vy_mps, vz_mps``, the vehicle's position and
velocity, world frame (+z up, metres, m/s); ``cmd_fwd_mps, cmd_right_mps,
cmd_down_mps``, the velocity command in the body FRD frame; ``state``;
``image_error_norm`` (empty when there is none). What the last three are depends
on who writes: ``simulate`` has the companion in the same process and writes its
command, its state (SEARCH, ALIGN, ...) and its IBVS image error; ``sitl`` sees
the companion only as MAVLink and writes the autopilot's velocity command to the
vehicle, the autopilot's flight mode (GUIDED, LAND, ...) and no image error.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from evland3d.outputs import LineFile

TRAJECTORY_COLUMNS = (
    "time_s",
    "x_m",
    "y_m",
    "z_m",
    "vx_mps",
    "vy_mps",
    "vz_mps",
    "cmd_fwd_mps",
    "cmd_right_mps",
    "cmd_down_mps",
    "state",
    "image_error_norm",
)


class TrajectoryCsv:
    """Writes ``trajectory.csv`` at ``path``, one :meth:`row` per physics step; a context manager.

    Through ``outputs.LineFile``, the one line writer: each row is written whole or not at all (a full
    disk cuts the file back to the last whole row before the ``OutputError`` naming it), and a second
    writer of the same file is refused.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._file = LineFile(self.path)
        self._write(TRAJECTORY_COLUMNS)

    def _write(self, fields) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="").writerow(fields)
        self._file.write_line(buf.getvalue())

    def row(
        self,
        time_s: float,
        position_world: np.ndarray,
        velocity_world: np.ndarray,
        command_body_frd: np.ndarray,
        state: str,
        image_error: float | None,
    ) -> None:
        """One step: (3,) position (m) and velocity (m/s) world, (3,) command (m/s) body FRD."""
        self._write(
            [
                f"{time_s:.3f}",
                *(f"{v:.4f}" for v in position_world),
                *(f"{v:.4f}" for v in velocity_world),
                *(f"{v:.4f}" for v in command_body_frd),
                state,
                "" if image_error is None else f"{image_error:.5f}",
            ]
        )

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> TrajectoryCsv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
