"""Write two MJCF files tnctl does not ship, as a user would bring them: a pendubot of other dimensions than the
shipped one and a fully actuated triple pendulum (docs/control.md, "A user's file").

    .venv/bin/python tools/example_files.py runs/files      # writes runs/files/my_pendubot.xml and triple.xml

my_pendubot: links 0.25 and 0.35 m, 0.6 and 0.4 kg, centres of mass 0.12 and 0.18 m, inertias about them 0.004
and 0.005 kg m^2, damping 0.002 N m s/rad, a ±4 N m shoulder motor, encoders of 1e-4 rad. triple: links 0.3, 0.25,
0.2 m of 0.3, 0.2, 0.1 kg, motors of ±4, ±2, ±1 N m on the three joints, the paper's 0.002 rad of measurement noise.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def chain(name: str, links: list[tuple[float, float, float, float]], motors: list[int], limits: list[float], noise: float) -> str:
    """A planar chain of hinges about +y, upright at 0: `links` (length, mass, centre of mass, inertia about it)."""
    joints = ["shoulder", "elbow", "wrist", "finger"][: len(links)]
    bodies, close = "", ""
    for i, (length, mass, com, inertia) in enumerate(links):
        pos = "0 0 0" if i == 0 else f"0 0 {links[i - 1][0]}"
        bodies += (
            f'<body name="link{i + 1}" pos="{pos}"><joint name="{joints[i]}" type="hinge" axis="0 1 0" damping="0.002"/>'
            f'<inertial pos="0 0 {com}" mass="{mass}" diaginertia="{inertia} {inertia} 1e-6"/>'
            f'<geom type="capsule" size="0.01" fromto="0 0 0 0 0 {length}" contype="0" conaffinity="0" density="0" mass="0"/>'
        )
        close += "</body>"
    motor = "".join(f'<motor name="{joints[j]}" joint="{joints[j]}" ctrlrange="-{limits[k]} {limits[k]}"/>' for k, j in enumerate(motors))
    sensors = "".join(f'<jointpos name="{j}_pos" joint="{j}" noise="{noise}"/>' for j in joints)
    qpos, qvel = " ".join(["0.02"] + ["0"] * (len(links) - 1)), " ".join(["0"] * len(links))
    return (
        f'<mujoco model="{name}"><compiler angle="radian" autolimits="true" inertiafromgeom="false"/>'
        f'<option timestep="0.001" integrator="RK4"/><worldbody>{bodies}{close}</worldbody>'
        f"<actuator>{motor}</actuator><sensor>{sensors}</sensor>"
        f'<keyframe><key name="start" qpos="{qpos}" qvel="{qvel}"/></keyframe></mujoco>\n'
    )


def write(out: Path) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    pendubot, triple = out / "my_pendubot.xml", out / "triple.xml"
    pendubot.write_text(chain("my_pendubot", [(0.25, 0.6, 0.12, 0.004), (0.35, 0.4, 0.18, 0.005)], [0], [4.0], noise=1e-4))
    links = [(0.3, 0.3, 0.15, 0.0025), (0.25, 0.2, 0.12, 0.001), (0.2, 0.1, 0.1, 0.0004)]
    triple.write_text(chain("triple", links, [0, 1, 2], [4.0, 2.0, 1.0], noise=0.002))
    return pendubot, triple


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", help="folder to write the files into")
    for path in write(Path(p.parse_args().out)):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
