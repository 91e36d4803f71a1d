"""``bldgctl buildings``: create, list, show and change buildings, directly on the database.

The fields and checks are the API's (``POST``/``PATCH /v1/buildings``): the same pydantic
schemas and cross-field rules, so a value the API refuses is refused here, as one line
naming the field, with a non-zero exit. Changes are audited with the actor ``cli``.
"""

from __future__ import annotations

import json
from typing import Any

import typer
from pydantic import BaseModel, ValidationError

from service.api.home_schemas import BuildingPatch, settings_errors
from service.api.problem import field_path
from service.api.schemas import BuildingCreate, BuildingOut
from service.cli.app import app
from service.cli.common import fail, migrated_engine
from service.core.errors import ConflictError, FieldError, InvalidError, NotFoundError
from service.db.session import make_sessionmaker, now_ts, session_scope
from service.repo.buildings import create_building, get_building, list_buildings, update_schedule
from service.repo.home import SETTING_COLUMNS, update_settings
from service.repo.params import add_param_version, check_theta_state

buildings_app = typer.Typer(help="Buildings (create, list, show, patch).", no_args_is_help=True)
app.add_typer(buildings_app, name="buildings")
ACTOR = "cli"
_SET_HELP = (
    "Any other field of the API's body as NAME=JSON, e.g. w_e_usd_per_kwh=0.3 or "
    'comfort_schedule_c=\'{"weekdays": [...], "weekend": [...]}\'; repeatable.'
)


def _pairs(values: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in values:
        name, sep, raw = item.partition("=")
        if not sep or not name:
            raise fail(f"--set {item!r}: expected NAME=JSON", code=2)
        try:
            out[name.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[name.strip()] = raw  # a bare word, e.g. timezone=Europe/Berlin
    return out


def _schedule(text: str | None) -> Any:
    if text is None:
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise fail(f"--comfort-schedule: not JSON ({exc.msg})", code=2) from None


def _validate(model: type[BaseModel], body: dict[str, Any]) -> Any:
    try:
        return model.model_validate(body)
    except ValidationError as exc:
        e = exc.errors()[0]
        msg = str(e.get("msg", "invalid")).removeprefix("Value error, ")
        more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
        raise fail(f"{field_path(e.get('loc', ()))}: {msg}{more}", code=2) from None


def _invalid(errors: list[FieldError]) -> typer.Exit:
    return fail("; ".join(f"{e.field}: {e.rule}" for e in errors), code=2)


def _echo(building: Any) -> None:
    typer.echo(json.dumps(BuildingOut.of(building).model_dump(), indent=2))


@buildings_app.command("create")
def create_command(
    building_id: str = typer.Option(..., "--id", help="Building id, e.g. house-1."),
    name: str = typer.Option(..., "--name", help="A name to show."),
    timezone: str = typer.Option(..., "--timezone", help="IANA time zone, e.g. Europe/Berlin."),
    p_hp_max_kw: float = typer.Option(..., "--p-hp-max-kw", help="Heat pump, electrical kW."),
    p_bh_max_kw: float = typer.Option(..., "--p-bh-max-kw", help="Backup heater, kW."),
    schedule: str | None = typer.Option(
        None, "--comfort-schedule", help="JSON: 24 setpoints (°C), or an object of days."
    ),
    sets: list[str] = typer.Option([], "--set", help=_SET_HELP),
) -> None:
    """Create a building (the API's POST /v1/buildings) and print it as JSON."""
    body: dict[str, Any] = {"id": building_id, "name": name, "timezone": timezone,
                            "p_hp_max_kw": p_hp_max_kw, "p_bh_max_kw": p_bh_max_kw,
                            **_pairs(sets)}  # fmt: skip
    if schedule is not None:
        body["comfort_schedule_c"] = _schedule(schedule)
    parsed: BuildingCreate = _validate(BuildingCreate, body)
    if parsed.theta_state is not None:
        errors = check_theta_state(parsed.theta_state.model_dump(), prefix="theta_state.")
        if errors:
            raise _invalid(errors)
    settings = {n: getattr(parsed, n) for n in SETTING_COLUMNS}
    errors = settings_errors(settings, parsed.p_hp_max_kw)
    if errors:
        raise _invalid(errors)
    with migrated_engine() as engine, session_scope(make_sessionmaker(engine)) as session:
        try:
            b = create_building(
                session, building_id=parsed.id, name=parsed.name, timezone=parsed.timezone,
                p_hp_max_kw=parsed.p_hp_max_kw, p_bh_max_kw=parsed.p_bh_max_kw,
                comfort_schedule_c=parsed.comfort_schedule_c,
                calibration_mode=parsed.calibration_mode, w_c=parsed.w_c_usd_per_degc_h,
                w_e=parsed.w_e_usd_per_kwh, w_d=parsed.w_d_usd_per_kw,
                latitude=parsed.latitude, longitude=parsed.longitude,
                forecast_provider=parsed.forecast_provider,
            )  # fmt: skip
        except ConflictError as exc:
            raise fail(str(exc)) from None
        for n, value in settings.items():
            setattr(b, n, value)
        if parsed.theta_state is not None:
            cost = None if parsed.theta_cost is None else parsed.theta_cost.model_dump()
            add_param_version(
                session, building_id=b.id, theta_state=parsed.theta_state.model_dump(),
                theta_cost=cost, reason="initial, set by bldgctl buildings create",
            )  # fmt: skip
        session.flush()
        _echo(b)
    typer.echo(
        f"created {building_id}; the first plan comes once 72 h of telemetry are stored "
        "(BLDGCTL_CYCLE_MIN_HISTORY_H); until then /action serves the comfort schedule",
        err=True,
    )


@buildings_app.command("list")
def list_command() -> None:
    """List buildings: id, time zone, heat pump and backup kW, name."""
    with migrated_engine() as engine, session_scope(make_sessionmaker(engine)) as session:
        typer.echo(f"{'id':<24}{'timezone':<22}{'hp kW':>7}{'bh kW':>7}  name")
        for b in list_buildings(session):
            typer.echo(
                f"{b.id:<24}{b.timezone:<22}{b.p_hp_max_kw:>7g}{b.p_bh_max_kw:>7g}  {b.name}"
            )


@buildings_app.command("show")
def show_command(building_id: str = typer.Argument(..., help="Building id.")) -> None:
    """Print a building as JSON (the API's GET /v1/buildings/{id})."""
    with migrated_engine() as engine, session_scope(make_sessionmaker(engine)) as session:
        try:
            _echo(get_building(session, building_id=building_id))
        except NotFoundError as exc:
            raise fail(str(exc)) from None


@buildings_app.command("patch")
def patch_command(
    building_id: str = typer.Argument(..., help="Building id."),
    schedule: str | None = typer.Option(
        None, "--comfort-schedule", help="JSON: 24 setpoints (°C), or an object of days."
    ),
    sets: list[str] = typer.Option([], "--set", help=_SET_HELP),
) -> None:
    """Change settings (the API's PATCH /v1/buildings/{id}); audited; prints the building."""
    body = _pairs(sets)
    if schedule is not None:
        body["comfort_schedule_c"] = _schedule(schedule)
    if not body:
        raise fail("nothing to change: give --comfort-schedule or --set NAME=JSON", code=2)
    parsed: BuildingPatch = _validate(BuildingPatch, body)
    sent = {n: getattr(parsed, n) for n in parsed.model_fields_set}
    if "comfort_band_c" in sent and sent["comfort_band_c"] is None:
        sent["comfort_band_c"] = 0.0
    new_schedule = sent.pop("comfort_schedule_c", None)
    if "comfort_schedule_c" in parsed.model_fields_set and new_schedule is None:
        raise fail("comfort_schedule_c: must be a schedule, not null", code=2)
    with migrated_engine() as engine, session_scope(make_sessionmaker(engine)) as session:
        try:
            b = get_building(session, building_id=building_id)
        except NotFoundError as exc:
            raise fail(str(exc)) from None
        merged = {n: getattr(b, n) for n in SETTING_COLUMNS} | sent
        errors = settings_errors(merged, float(b.p_hp_max_kw))
        if errors:
            raise _invalid(errors)
        now = now_ts()
        try:
            update_settings(session, building=b, changes=sent, actor=ACTOR, now_ts=now)
        except InvalidError as exc:
            raise fail(str(exc)) from None
        if new_schedule is not None:
            update_schedule(session, building=b, schedule_c=new_schedule, actor=ACTOR, now_ts=now)
        _echo(b)
