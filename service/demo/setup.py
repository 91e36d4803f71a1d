"""The demo building, its API keys, and the thermostat-controlled history it starts from.

Re-running the demo on the same database resets the demo building: every row that names
it (telemetry, forecasts, plans, parameter versions, cycle runs, audit entries, its
keys) is deleted, and so are operator keys an earlier demo created (label
``demo-operator``, revoked). The tables are read from the database itself, so tables
added by later migrations are covered too.
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import Engine, MetaData, delete, select, update
from sqlalchemy.orm import Session, sessionmaker

from controller.sim.house import House
from controller.sim.thermostat import ThermostatController
from service.db.models import ApiKey, Building
from service.db.session import now_ts, session_scope
from service.demo.gateway_loop import VirtualGateway
from service.demo.house import Sample
from service.repo.buildings import create_building
from service.repo.keys import create_key

DEMO_BUILDING_ID = "demo"
DEMO_TIMEZONE = "America/New_York"
OPERATOR_LABEL = "demo-operator"
# In ``initial`` mode a new discomfort price is recalibrated in full at the next cycle, so
# the demo's plan answers a price change at once; ``online`` moves θ_cost one gradient
# step per hour (the API's default for a building).
DEMO_CALIBRATION_MODE = "initial"


@dataclass(frozen=True)
class DemoKeys:
    """The keys created for one demo run (full tokens; only their hashes are stored)."""

    operator: str
    homeowner: str
    gateway: str


def reset_building(engine: Engine, building_id: str) -> bool:
    """Delete the building and every row naming it; whether it existed."""
    meta = MetaData()
    meta.reflect(bind=engine)
    with engine.begin() as conn:
        buildings = meta.tables[Building.__tablename__]
        existed = (
            conn.execute(select(buildings.c.id).where(buildings.c.id == building_id)).first()
            is not None
        )
        # Children first: reverse dependency order, so foreign keys never block a delete.
        for table in reversed(meta.sorted_tables):
            if table.name != buildings.name and "building_id" in table.c:
                conn.execute(delete(table).where(table.c.building_id == building_id))
        conn.execute(delete(buildings).where(buildings.c.id == building_id))
    return existed


def create_demo_building(
    factory: sessionmaker[Session],
    house: House,
    *,
    building_id: str = DEMO_BUILDING_ID,
    timezone: str = DEMO_TIMEZONE,
    calibration_mode: str = DEMO_CALIBRATION_MODE,
) -> None:
    """The building for ``house``: its power limits and comfort schedule, default prices
    (w_e 0.15 $/kWh, w_c 0.2 $/°C·h, w_d 0.8 $/kW)."""
    with session_scope(factory) as session:
        create_building(
            session,
            building_id=building_id,
            name=f"Demo: simulated {house.name} house",
            timezone=timezone,
            p_hp_max_kw=house.p_hp_max_kw,
            p_bh_max_kw=house.p_bh_max_kw,
            comfort_schedule_c=house.schedule.to_wire(),
            calibration_mode=calibration_mode,
        )


def create_demo_keys(factory: sessionmaker[Session], building_id: str) -> DemoKeys:
    """An operator, a homeowner and a gateway key; earlier demo operator keys are revoked."""
    with session_scope(factory) as session:
        session.execute(
            update(ApiKey)
            .where(ApiKey.label == OPERATOR_LABEL, ApiKey.revoked_ts.is_(None))
            .values(revoked_ts=now_ts())
        )
        _, operator = create_key(session, role="operator", label=OPERATOR_LABEL)
        _, homeowner = create_key(
            session, role="homeowner", building_id=building_id, label="demo-homeowner"
        )
        _, gateway = create_key(
            session, role="gateway", building_id=building_id, label="demo-gateway"
        )
    return DemoKeys(operator=operator, homeowner=homeowner, gateway=gateway)


def post_thermostat_history(
    gateway: VirtualGateway,
    until_ts: int,
    *,
    thermostat: ThermostatController | None = None,
    batch_steps: int = 288,
) -> ThermostatController:
    """Run the existing controller — the PI thermostat on the house's comfort schedule —
    until ``until_ts``, posting its telemetry through the API in batches.

    Returns the thermostat in its final state, so a counterfactual can carry on with it.
    """
    house = gateway.house
    thermostat = thermostat or ThermostatController(house.u_max_kw)
    lost = gateway.field.lost  # field conditions: rows lost on the way
    batch: list[Sample] = []
    while house.now_ts < until_ts:
        t_h = house.t_h(house.now_ts)
        obs = house.observation(house.schedule_target_c(house.now_ts))
        p_hp, p_bh = thermostat.act(obs)
        sample = house.step(float(p_hp[0]), float(p_bh[0]))
        if lost is None or lost.keep(t_h):
            batch.append(sample)
        if len(batch) >= batch_steps:
            gateway.post_samples(batch)
            batch = []
    gateway.post_samples(batch)
    return thermostat
