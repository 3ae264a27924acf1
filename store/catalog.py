"""The catalog: a database of every product, every stack's status per step and every sol.

SQLAlchemy 2 ORM over SQLite (``<store>/catalog.sqlite``) by default, or any SQLAlchemy URL
(e.g. ``postgresql+psycopg://...``) given as the argument or in ``MITK_CATALOG_URL``. This is the
partition view Prefect lacks: ``mitk status``, the backfill flow and the browser read it.

SQLite and several processes: the file is put in WAL mode (readers never block the writer),
every connection waits up to `BUSY_TIMEOUT_S` for a lock, and every write transaction starts
with ``BEGIN IMMEDIATE`` so it takes the write lock up front. (A plain deferred transaction that
reads and then writes can fail at once with "database is locked" when another process wrote
in between; waiting does not help it, taking the lock first does.)
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import (
    JSON,
    DateTime,
    ForeignKey,
    Integer,
    String,
    Text,
    create_engine,
    event,
    func,
    select,
    update,
)
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column

from mitk_ops.errors import BadInputError
from schemas.provenance import Provenance
from schemas.store import (
    FINAL_STEPS,
    STEP_STATUSES,
    STEPS,
    CatalogProduct,
    SolSummary,
    StackSummary,
    StepRecord,
)
from store.layout import CATALOG_FILENAME, validate_rover, validate_sol, validate_stack_id

__all__ = [
    "Catalog",
    "CATALOG_URL_ENV",
    "BUSY_TIMEOUT_S",
    "STACK_LOCK_STALE_S",
    "catalog_url",
    "stack_overall_status",
]

CATALOG_URL_ENV = "MITK_CATALOG_URL"
BUSY_TIMEOUT_S = 60.0
#: A stack lock not refreshed for this long is a dead run's (every step refreshes it).
STACK_LOCK_STALE_S = 1800.0

# Precedence of a stack's overall status, worst first (see StackSummary).
_STATUS_ORDER = ("failed", "running", "stale", "pending", "done")
_T = TypeVar("_T")


def _now() -> datetime:
    return datetime.now(UTC)


def _aware(moment: datetime) -> datetime:
    """SQLite gives stored times back without their zone; they were stored in UTC."""
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)


class _Base(DeclarativeBase):
    pass


class _SolRow(_Base):
    # A sol is recorded as soon as a downlink touches it, so a sol whose files held no MI
    # stack still counts as processed (not "missing") for backfills.
    __tablename__ = "sols"

    rover: Mapped[str] = mapped_column(String(16), primary_key=True)
    sol: Mapped[int] = mapped_column(Integer, primary_key=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=_now)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=_now)


class _StackRow(_Base):
    __tablename__ = "stacks"

    stack_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    rover: Mapped[str] = mapped_column(String(16), index=True)
    sol: Mapped[int] = mapped_column(Integer, index=True)
    kind: Mapped[str] = mapped_column(String(32), default="focus")
    n_images: Mapped[int] = mapped_column(Integer)
    reference_index: Mapped[int] = mapped_column(Integer, default=0)
    members: Mapped[list[str]] = mapped_column(JSON, default=list)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=_now)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=_now)


class _StepRow(_Base):
    __tablename__ = "stack_steps"

    stack_id: Mapped[str] = mapped_column(
        ForeignKey("stacks.stack_id", ondelete="CASCADE"), primary_key=True
    )
    step: Mapped[str] = mapped_column(String(16), primary_key=True)
    status: Mapped[str] = mapped_column(String(16), index=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    algorithm_version: Mapped[str | None] = mapped_column(String(64), nullable=True)
    input_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    updated_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=_now)


class _LockRow(_Base):
    # One row per stack being processed: who holds it and when they last said so.
    __tablename__ = "stack_locks"

    stack_id: Mapped[str] = mapped_column(String(128), primary_key=True)
    owner: Mapped[str] = mapped_column(String(256))
    acquired_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=_now)
    refreshed_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=_now)


class _ProductRow(_Base):
    __tablename__ = "products"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    path: Mapped[str] = mapped_column(String(1024), unique=True)
    sha256: Mapped[str] = mapped_column(String(64))
    kind: Mapped[str] = mapped_column(String(64))
    stack_id: Mapped[str | None] = mapped_column(String(128), index=True, nullable=True)
    step: Mapped[str | None] = mapped_column(String(16), nullable=True)
    provenance: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=_now)


def catalog_url(url_or_store_root: str | Path | None = None) -> str:
    """Resolve the catalog's SQLAlchemy URL.

    Parameters
    ----------
    url_or_store_root : str or Path, optional
        A SQLAlchemy URL (anything with ``://``) is used as it is. A store root gives
        ``$MITK_CATALOG_URL`` if that is set, else ``sqlite:///<root>/catalog.sqlite``.
        None means ``$MITK_CATALOG_URL``, which must then be set.

    Returns
    -------
    str
    """
    if url_or_store_root is not None and "://" in str(url_or_store_root):
        return str(url_or_store_root)
    env_url = os.environ.get(CATALOG_URL_ENV)
    if env_url:
        return env_url
    if url_or_store_root is None:
        raise BadInputError(f"no catalog: give a store root or set {CATALOG_URL_ENV}")
    return f"sqlite:///{Path(url_or_store_root).resolve() / CATALOG_FILENAME}"


def stack_overall_status(step_statuses: Mapping[str, str]) -> str:
    """A stack's status from its steps' statuses (step -> status).

    ``failed`` if any step failed, else ``running``, else ``stale``; ``done`` only when
    a final step (``publish``; ``mesh`` for stereo pairs) is done and every recorded step is
    done; otherwise ``pending``.
    """
    values = set(step_statuses.values())
    for status in ("failed", "running", "stale"):
        if status in values:
            return status
    finished = any(step_statuses.get(step) == "done" for step in FINAL_STEPS.values())
    if finished and values <= {"done"}:
        return "done"
    return "pending"


def _overall(statuses: Iterable[str]) -> str:
    present = set(statuses)
    for status in _STATUS_ORDER:
        if status in present:
            return status
    return "done"  # no stacks at all: nothing left to do


class Catalog:
    """The store's catalog database.

    Parameters
    ----------
    url_or_store_root : str or Path, optional
        A SQLAlchemy URL, or the store root (see `catalog_url`).
    create : bool
        Create missing tables (and the SQLite file). The browser passes False: it only reads,
        and an absent catalog is an error for it rather than a new empty file.
    echo : bool
        Log SQL (debugging).

    Examples
    --------
    An in-memory catalog (a store's is ``Catalog(store_root)``):

    >>> cat = Catalog("sqlite://")
    >>> summary = cat.upsert_stack("s1", rover="sim", sol=1, n_images=3, members=["a", "b", "c"])
    >>> step = cat.set_step("s1", "register", "done", algorithm_version="1")
    >>> cat.stack("s1").steps["register"].status
    'done'
    """

    def __init__(
        self,
        url_or_store_root: str | Path | None = None,
        *,
        create: bool = True,
        echo: bool = False,
    ):
        self.url = catalog_url(url_or_store_root)
        url = make_url(self.url)
        self.is_sqlite = url.get_backend_name() == "sqlite"
        kwargs: dict[str, Any] = {"echo": echo}
        if self.is_sqlite:
            database = url.database or ""
            if database and database != ":memory:":
                if not create and not Path(database).exists():
                    raise BadInputError("no catalog database (run the pipeline first)", database)
                Path(database).parent.mkdir(parents=True, exist_ok=True)
            kwargs["connect_args"] = {"timeout": BUSY_TIMEOUT_S}
        self.engine: Engine = create_engine(self.url, **kwargs)
        if self.is_sqlite:
            _configure_sqlite(self.engine)
        # Same pool, but transactions begin with BEGIN IMMEDIATE on SQLite (see module doc).
        self._write_engine = self.engine.execution_options(mitk_write=True)
        if create:
            _Base.metadata.create_all(self._write_engine)

    # -- plumbing -----------------------------------------------------------------------
    def close(self) -> None:
        """Close every pooled connection."""
        self.engine.dispose()

    def __enter__(self) -> Catalog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Catalog({self.engine.url.render_as_string(hide_password=True)!r})"

    @contextmanager
    def _reading(self) -> Iterator[Session]:
        with Session(self.engine, expire_on_commit=False) as session, session.begin():
            yield session

    @contextmanager
    def _writing(self) -> Iterator[Session]:
        with Session(self._write_engine, expire_on_commit=False) as session, session.begin():
            yield session

    def _write_retrying(self, work: Callable[[Session], _T]) -> _T:
        # On PostgreSQL two writers can both find a row missing and both insert it: the loser
        # gets IntegrityError and simply does its update again (SQLite serialises writers).
        for attempt in range(3):
            try:
                with self._writing() as session:
                    return work(session)
            except IntegrityError:
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")

    # -- locks --------------------------------------------------------------------------
    def try_lock_stack(
        self, stack_id: str, owner: str, *, stale_after_s: float = STACK_LOCK_STALE_S
    ) -> tuple[bool, str]:
        """Take the processing lock of `stack_id` for `owner` unless someone else holds it.

        A lock not refreshed for `stale_after_s` seconds belongs to a run that died
        (killed, crashed machine) and is taken over. Re-taking one's own lock refreshes it.

        Returns
        -------
        acquired : bool
        holder : str
            Who holds it now: `owner` when acquired (or taken over), else the other owner.
        """
        validate_stack_id(stack_id)

        def work(session: Session) -> tuple[bool, str]:
            row = session.get(_LockRow, stack_id)
            now = _now()
            if row is not None and row.owner != owner:
                age = (now - _aware(row.refreshed_at)).total_seconds()
                if age < stale_after_s:
                    return False, row.owner
                session.delete(row)
                session.flush()
                row = None
            if row is None:
                session.add(_LockRow(stack_id=stack_id, owner=owner, acquired_at=now,
                                     refreshed_at=now))
            else:
                row.refreshed_at = now
            return True, owner

        return self._write_retrying(work)

    def unlock_stack(self, stack_id: str, owner: str) -> None:
        """Release `owner`'s lock of `stack_id` (nothing if another owner holds it)."""

        def work(session: Session) -> None:
            row = session.get(_LockRow, stack_id)
            if row is not None and row.owner == owner:
                session.delete(row)

        self._write_retrying(work)

    # -- writing ------------------------------------------------------------------------
    def record_sol(self, rover: str, sol: int) -> None:
        """Record that `sol` of `rover` was processed, even if it held no stack."""
        validate_rover(rover)
        validate_sol(sol)

        def work(session: Session) -> None:
            _touch_sol(session, rover, sol)

        self._write_retrying(work)

    def upsert_stack(
        self,
        stack_id: str,
        *,
        rover: str,
        sol: int,
        n_images: int,
        members: Sequence[str],
        reference_index: int = 0,
        kind: str = "focus",
    ) -> StackSummary:
        """Create or update a stack (and its sol).

        Parameters
        ----------
        stack_id : str
            Stable id (safe characters only).
        rover : str
            ``spirit``, ``opportunity`` or ``sim``.
        sol : int
            Mission sol.
        n_images : int
            Number of images in the stack.
        members : sequence of str
            The images' product names (or paths), in stack order.
        reference_index : int
            Index of the reference image in `members`.
        kind : str
            ``"focus"`` for a focus stack (others later, e.g. stereo pairs).

        Returns
        -------
        StackSummary
        """
        validate_stack_id(stack_id)
        validate_rover(rover)
        validate_sol(sol)
        members = [str(m) for m in members]
        if n_images != len(members):
            raise BadInputError(f"stack {stack_id}: n_images={n_images} but {len(members)} members")
        if not 0 <= reference_index < max(n_images, 1):
            raise BadInputError(f"stack {stack_id}: reference index {reference_index} out of range")

        def work(session: Session) -> None:
            row = session.get(_StackRow, stack_id)
            now = _now()
            if row is None:
                row = _StackRow(stack_id=stack_id, created_at=now)
                session.add(row)
            row.rover, row.sol, row.kind = rover, sol, kind
            row.n_images, row.reference_index, row.members = n_images, reference_index, members
            row.updated_at = now
            _touch_sol(session, rover, sol)

        self._write_retrying(work)
        return self.stack(stack_id)

    def set_step(
        self,
        stack_id: str,
        step: str,
        status: str,
        *,
        error: str | None = None,
        algorithm_version: str | None = None,
        input_hash: str | None = None,
    ) -> StepRecord:
        """Set the status of one step of a stack.

        Parameters
        ----------
        stack_id : str
            A stack already recorded with `upsert_stack`.
        step : {'ingest', 'shadow', 'register', 'parallax', 'merge', 'publish', 'stereo', 'mesh'}
        status : {'pending', 'running', 'done', 'failed', 'stale'}
        error : str, optional
            What went wrong (kept only with ``failed``; cleared otherwise).
        algorithm_version, input_hash : str, optional
            Recorded when given; left as they were when None (so ``running`` keeps the
            version of the last ``done`` until the step finishes).

        Returns
        -------
        StepRecord
        """
        if step not in STEPS:
            raise BadInputError(f"unknown step {step!r} (expected one of {', '.join(STEPS)})")
        if status not in STEP_STATUSES:
            raise BadInputError(
                f"unknown status {status!r} (expected one of {', '.join(STEP_STATUSES)})"
            )

        def work(session: Session) -> StepRecord:
            stack = session.get(_StackRow, stack_id)
            if stack is None:
                raise KeyError(f"unknown stack {stack_id!r}: upsert_stack it first")
            row = session.get(_StepRow, (stack_id, step))
            if row is None:
                row = _StepRow(stack_id=stack_id, step=step)
                session.add(row)
            now = _now()
            row.status = status
            row.error = error if status == "failed" else None
            if algorithm_version is not None:
                row.algorithm_version = algorithm_version
            if input_hash is not None:
                row.input_hash = input_hash
            row.updated_at = now
            stack.updated_at = now
            _touch_sol(session, stack.rover, stack.sol)
            session.flush()
            return _step_record(row)

        return self._write_retrying(work)

    def record_product(
        self,
        path: str,
        sha256: str,
        kind: str,
        *,
        stack_id: str | None = None,
        step: str | None = None,
        provenance: Provenance | dict[str, Any] | None = None,
    ) -> CatalogProduct:
        """Record (or update) a product by its store-relative path.

        Parameters
        ----------
        path : str
            POSIX path relative to the store root.
        sha256 : str
            Hex SHA-256 of the file.
        kind : str
            Product kind (``"merged"``, ``"registered"``, ``"preview"``...).
        stack_id, step : str, optional
            Which stack and step made it.
        provenance : Provenance or dict, optional

        Returns
        -------
        CatalogProduct
        """
        if Path(path).is_absolute() or ".." in Path(path).parts:
            raise BadInputError("product paths in the catalog are relative to the store root", path)
        prov = None
        if provenance is not None:
            prov = Provenance.model_validate(provenance).model_dump(mode="json")

        def work(session: Session) -> CatalogProduct:
            row = session.scalar(select(_ProductRow).where(_ProductRow.path == path))
            if row is None:
                row = _ProductRow(path=path, created_at=_now())
                session.add(row)
            elif row.sha256 != sha256:
                row.created_at = _now()  # a new version of the product
            row.sha256, row.kind, row.stack_id, row.step, row.provenance = (
                sha256,
                kind,
                stack_id,
                step,
                prov,
            )
            session.flush()
            return _catalog_product(row)

        return self._write_retrying(work)

    def mark_stale(self, step: str, current_algorithm_version: str) -> int:
        """Mark `step` stale wherever it was done with another algorithm version.

        Returns
        -------
        n : int
            Number of stack steps marked stale.
        """
        if step not in STEPS:
            raise BadInputError(f"unknown step {step!r}")
        with self._writing() as session:
            result = session.execute(
                update(_StepRow)
                .where(
                    _StepRow.step == step,
                    _StepRow.status == "done",
                    (_StepRow.algorithm_version != current_algorithm_version)
                    | _StepRow.algorithm_version.is_(None),
                )
                .values(status="stale", updated_at=_now())
            )
            return int(result.rowcount or 0)

    # -- reading ------------------------------------------------------------------------
    def rovers(self) -> list[str]:
        """Rovers with at least one recorded sol, in mission order (spirit, opportunity, sim)."""
        with self._reading() as session:
            found = set(session.scalars(select(_SolRow.rover).distinct()))
        order = {"spirit": 0, "opportunity": 1, "sim": 2}
        return sorted(found, key=lambda r: (order.get(r, 99), r))

    def sols(self, rover: str) -> list[SolSummary]:
        """Every recorded sol of `rover` with its stacks counted by status, by sol number."""
        with self._reading() as session:
            sols = list(session.scalars(select(_SolRow.sol).where(_SolRow.rover == rover)))
            per_stack = self._stack_statuses(session, _StackRow.rover == rover)
        counts: dict[int, list[str]] = {sol: [] for sol in sols}
        for (_stack_id, sol), status in per_stack.items():
            counts.setdefault(sol, []).append(status)
        return [_sol_summary(rover, sol, counts[sol]) for sol in sorted(counts)]

    def sol(self, rover: str, sol: int) -> SolSummary | None:
        """One sol's summary, or None if the sol is not recorded."""
        with self._reading() as session:
            if session.get(_SolRow, (rover, sol)) is None:
                return None
            per_stack = self._stack_statuses(
                session, (_StackRow.rover == rover) & (_StackRow.sol == sol)
            )
        return _sol_summary(rover, sol, list(per_stack.values()))

    def stacks(self, rover: str, sol: int) -> list[StackSummary]:
        """The stacks of one sol with their steps, ordered by creation then id."""
        with self._reading() as session:
            rows = list(
                session.scalars(
                    select(_StackRow)
                    .where(_StackRow.rover == rover, _StackRow.sol == sol)
                    .order_by(_StackRow.created_at, _StackRow.stack_id)
                )
            )
            steps = self._steps_of(session, [r.stack_id for r in rows])
        return [_stack_summary(row, steps.get(row.stack_id, [])) for row in rows]

    def stack(self, stack_id: str) -> StackSummary | None:
        """One stack with its steps, or None if unknown."""
        with self._reading() as session:
            row = session.get(_StackRow, stack_id)
            if row is None:
                return None
            steps = self._steps_of(session, [stack_id])
        return _stack_summary(row, steps.get(stack_id, []))

    def stack_status(self, stack_id: str) -> dict[str, Any]:
        """A stack's status as a plain dict (the `StackSummary` fields).

        Keys include ``status``, ``failed_step``, ``error``, ``running_step`` and ``steps``
        (step -> {status, error, algorithm_version, input_hash, updated_at}).

        Raises
        ------
        KeyError
            If the stack is unknown.
        """
        summary = self.stack(stack_id)
        if summary is None:
            raise KeyError(f"unknown stack {stack_id!r}")
        return summary.model_dump()

    def products(self, stack_id: str) -> list[CatalogProduct]:
        """Every recorded product of a stack, by path."""
        with self._reading() as session:
            rows = session.scalars(
                select(_ProductRow)
                .where(_ProductRow.stack_id == stack_id)
                .order_by(_ProductRow.path)
            )
            return [_catalog_product(row) for row in rows]

    def sols_needing_work(
        self, rover: str, sol_range: Iterable[int], force: bool = False
    ) -> list[int]:
        """Sols of `sol_range` a backfill should (re)process.

        Parameters
        ----------
        rover : str
        sol_range : iterable of int
            E.g. ``range(a, b + 1)`` for ``--sols a-b``.
        force : bool
            Every sol of the range.

        Returns
        -------
        sols : list of int
            Sorted; by default those not recorded yet or whose status is not ``done``
            (failed, stale, pending or running: a running sol left by a killed process must be
            picked up again).
        """
        wanted = sorted({validate_sol(int(s)) for s in sol_range})
        if force:
            return wanted
        status = {s.sol: s.status for s in self.sols(rover)}
        return [sol for sol in wanted if status.get(sol) != "done"]

    # -- query helpers ------------------------------------------------------------------
    @staticmethod
    def _stack_statuses(session: Session, where) -> dict[tuple[str, int], str]:
        # One grouped query, one row per (stack, step status): enough to derive every
        # stack's status without loading the step rows (sol pages of 50+ stacks stay fast).
        stmt = (
            select(_StackRow.stack_id, _StackRow.sol, _StepRow.step, _StepRow.status)
            .outerjoin(_StepRow, _StepRow.stack_id == _StackRow.stack_id)
            .where(where)
        )
        steps: dict[tuple[str, int], dict[str, str]] = {}
        for stack_id, sol, step, status in session.execute(stmt):
            entry = steps.setdefault((stack_id, sol), {})
            if step is not None:
                entry[step] = status
        return {key: stack_overall_status(value) for key, value in steps.items()}

    @staticmethod
    def _steps_of(session: Session, stack_ids: list[str]) -> dict[str, list[_StepRow]]:
        if not stack_ids:
            return {}
        out: dict[str, list[_StepRow]] = {}
        for row in session.scalars(select(_StepRow).where(_StepRow.stack_id.in_(stack_ids))):
            out.setdefault(row.stack_id, []).append(row)
        return out

    def count_products(self) -> int:
        """Number of product rows (all stacks)."""
        with self._reading() as session:
            return int(session.scalar(select(func.count()).select_from(_ProductRow)) or 0)


def _configure_sqlite(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection, _record) -> None:
        # Let SQLAlchemy emit BEGIN itself (below) instead of the sqlite3 module's implicit
        # one, so that reads are transactional and writes can take the lock up front.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        cursor.execute("PRAGMA journal_mode = WAL")
        cursor.execute("PRAGMA synchronous = NORMAL")  # safe in WAL mode; durable at checkpoint
        cursor.execute("PRAGMA foreign_keys = ON")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection) -> None:
        write = connection.get_execution_options().get("mitk_write", False)
        connection.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")


def _touch_sol(session: Session, rover: str, sol: int) -> None:
    row = session.get(_SolRow, (rover, sol))
    now = _now()
    if row is None:
        session.add(_SolRow(rover=rover, sol=sol, created_at=now, updated_at=now))
    else:
        row.updated_at = now


def _step_record(row: _StepRow) -> StepRecord:
    return StepRecord(
        step=row.step,
        status=row.status,
        error=row.error,
        algorithm_version=row.algorithm_version,
        input_hash=row.input_hash,
        updated_at=row.updated_at,
    )


def _stack_summary(row: _StackRow, steps: list[_StepRow]) -> StackSummary:
    records = {s.step: _step_record(s) for s in sorted(steps, key=lambda s: STEPS.index(s.step))}
    status = stack_overall_status({name: rec.status for name, rec in records.items()})
    failed = next((r for r in records.values() if r.status == "failed"), None)
    running = next((r for r in records.values() if r.status == "running"), None)
    return StackSummary(
        stack_id=row.stack_id,
        rover=row.rover,
        sol=row.sol,
        kind=row.kind,
        n_images=row.n_images,
        reference_index=row.reference_index,
        members=list(row.members or []),
        status=status,
        failed_step=failed.step if failed else None,
        error=failed.error if failed else None,
        running_step=running.step if running else None,
        steps=records,
        created_at=row.created_at,
        updated_at=row.updated_at,
    )


def _sol_summary(rover: str, sol: int, statuses: list[str]) -> SolSummary:
    return SolSummary(
        rover=rover,
        sol=sol,
        n_stacks=len(statuses),
        n_done=statuses.count("done"),
        n_failed=statuses.count("failed"),
        n_stale=statuses.count("stale"),
        n_pending=statuses.count("pending"),
        n_running=statuses.count("running"),
        status=_overall(statuses),
    )


def _catalog_product(row: _ProductRow) -> CatalogProduct:
    return CatalogProduct(
        path=row.path,
        sha256=row.sha256,
        kind=row.kind,
        stack_id=row.stack_id,
        step=row.step,
        provenance=Provenance.model_validate(row.provenance) if row.provenance else None,
        created_at=row.created_at,
    )
