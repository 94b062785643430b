"""The shipped engine family's steady states and paper-scenario ranges (docs/engine-model.md, 8).

.venv/bin/python bench/engine_family.py
"""

from virtual_ecu.engine import load_engine, shipped_engines
from virtual_ecu.mvem import steady_state
from virtual_ecu.scenario import load_scenario
from virtual_ecu.simulate import simulate

print(
    "| engine | displacement, manifold | throttle | inertia | steady 20 / 40 / 60 deg (rpm, kPa) "
    "| paper-scenario speed range | peak fuel | sensors beyond Set A |"
)
print("|---|---|---|---|---|---|---|---|")
for n in ["set_a", *shipped_engines()]:
    e = load_engine(n)
    p, s = e.params, e.sensors
    states = [steady_state(t, p) for t in (20, 40, 60)]
    st = " / ".join(f"{x.n_krpm * 1000:.0f}, {x.p_i_bar * 100:.0f}" for x in states)
    r = simulate(load_scenario("paper"), p, sensors=s)
    thr = f"{p.throttle_law}, m_at1 {p.m_at1_kg_sqrtk_per_s_bar:g}"
    if p.throttle_law == "power":
        thr += f", exp {p.throttle_exponent:g}"
    sens = ", ".join(f"{k} {v:g}" for k, v in vars(s).items() if v not in (0.0, None))
    print(
        f"| `{n}` | {p.v_d_m3 * 1e3:.2f} L, {p.v_i_m3 * 1e3:.2f} L | {thr} | "
        f"{p.inertia_kg_m2:g} kg m2 | {st} | {r.speed_rpm.min():.0f}-{r.speed_rpm.max():.0f} rpm | "
        f"{r.fuel_gps.max():.2f} g/s | {sens or '(the scenario' + chr(39) + 's)'} |"
    )
