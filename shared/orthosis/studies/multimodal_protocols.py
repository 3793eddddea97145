"""The lab's multimodal recordings (``dm`` 2022-09-19, ``av`` 2022-11-17: EMG e1..e8 and the
orthosis motor position) as study protocols, each run twice — with every feature the loader
yields (``lab-emg-motor``) and with e1..e8 only (``lab-emg-only``) — so that the report
shows what the motor view adds.

The protocol, fixed from the recordings' labels and motor traces before any method was run:

- Calibration (se-, sm-, dssm-partial, aligned-dssm): the first 40 s of one session per
  subject. 40 s, not lab-30s's 30 s, because 30 s cuts ``dm_21`` 1.2 s into its first close;
  40 s holds one whole relax → open → relax → close → relax cycle (every class, every
  transition) in both calibration sessions.
- ``dm`` calibrates on ``dm_21``: its motor moves from the start (retracts at ~17 s, extends
  at ~31 s), as in the paper's abbreviated protocol (arm off table, motor on). In ``dm_12``
  the motor stays still for its first ~65 s.
- ``av`` calibrates on ``av_12``: neither ``av`` session moves its motor in its first part
  (``av_12`` from ~103 s only, ``av_21`` never: 6–14 counts throughout), so ``av`` is
  calibrated with the motor still and meets it moving only in the tests — a drift of the
  motor view itself, and the honest case for a lab that calibrates with the motor off.
- se-full: the first half of the calibration session, to the nearest 10 s (``dm_21``
  0–70 s of 137.6 s, ``av_12`` 0–100 s of 199.2 s); it contains the 40 s calibration.
- Tests: the calibration session after se-full's part (``dm_21`` from 70 s, ``av_12`` from
  100 s) and the subject's other session, whole (``dm_12``, ``av_21``).

No test label is used to fit or to choose anything; the references (ceilings, always-extend)
are those of ``real_data_study``. The ensembles' subsets come from ``random_subsets`` over all
nine features (3–6 each, so a learner holds the motor with probability 1/3–2/3), which is the
paper's rule: "the features for each base learner are selected randomly from x" (Sec. VI-B).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from orthosis.studies.real_data_study import StudyProtocol, StudyRow

WITH_MOTOR = "lab-emg-motor"
EMG_ONLY = "lab-emg-only"
CALIBRATION_SECONDS = 40


@dataclass(frozen=True)
class SubjectSessions:
    """One subject's recordings below the data folder: the session calibrated on (its first
    ``CALIBRATION_SECONDS`` and, for se-full, its first ``full_seconds``) and the other."""

    subject: str
    folder: Path  # relative to the data folder
    calibration: str  # CSV stem
    full_seconds: int
    other: str  # CSV stem


SUBJECTS = (
    SubjectSessions("dm", Path("roam-orthosis") / "2022_09_19", "dm_21", 70, "dm_12"),
    SubjectSessions("av", Path("roam-orthosis") / "2022_11_17", "av_12", 100, "av_21"),
)


def subject_protocols(root: Path, sessions: SubjectSessions) -> list[StudyProtocol]:
    """The with-motor and the EMG-only protocol of one subject (sources below ``root``)."""
    folder = root / sessions.folder
    calibration = str(folder / f"{sessions.calibration}.csv")
    full = sessions.full_seconds
    tests = (
        (f"{sessions.calibration} from {full} s", f"{calibration}#seconds={full}-"),
        (sessions.other, str(folder / f"{sessions.other}.csv")),
    )
    return [
        StudyProtocol(
            name,
            sessions.subject,
            f"{calibration}#seconds=0-{CALIBRATION_SECONDS}",
            f"{calibration}#seconds=0-{full}",
            tests,
            emg_only=emg_only,
        )
        for name, emg_only in ((WITH_MOTOR, False), (EMG_ONLY, True))
    ]


def multimodal_protocols(root: Path) -> list[StudyProtocol]:
    """Both protocols of every subject whose two sessions are present under ``root``."""
    found: list[StudyProtocol] = []
    for sessions in SUBJECTS:
        folder = root / sessions.folder
        stems = (sessions.calibration, sessions.other)
        if all((folder / f"{stem}.csv").is_file() for stem in stems):
            found += subject_protocols(root, sessions)
    return found


@dataclass(frozen=True)
class ViewEffect:
    """One method on one (subject, session), with and without the motor view (seed means):
    accuracy, open / close recall and oracle updates per run, each as (with, without)."""

    subject: str
    session: str
    method: str
    accuracy: tuple[float, float]
    open_recall: tuple[float, float]
    close_recall: tuple[float, float]
    oracle_updates: tuple[float, float]

    @property
    def accuracy_gain(self) -> float:
        return self.accuracy[0] - self.accuracy[1]


def view_effects(rows: Sequence[StudyRow]) -> list[ViewEffect]:
    """Pair each ``lab-emg-motor`` row with the ``lab-emg-only`` row of the same subject,
    session and method (rows without a partner are left out), in the order of ``rows``."""
    without = {(r.subject, r.session, r.method): r for r in rows if r.protocol == EMG_ONLY}
    effects = []
    for row in rows:
        partner = without.get((row.subject, row.session, row.method))
        if row.protocol != WITH_MOTOR or partner is None:
            continue
        effects.append(
            ViewEffect(
                row.subject,
                row.session,
                row.method,
                (row.accuracy, partner.accuracy),
                (row.intent_recall[1], partner.intent_recall[1]),
                (row.intent_recall[2], partner.intent_recall[2]),
                (row.oracle_updates, partner.oracle_updates),
            )
        )
    return effects
