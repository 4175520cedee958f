"""Build the model, hold the home pose against gravity, and allocate along eq. 54."""

import numpy as np

from cpppms_ocp import CpppmsModel, Params
from cpppms_ocp.allocation import Allocator
from cpppms_ocp.references import make_reference


def main() -> dict:
    model = CpppmsModel(Params())
    allocator = Allocator(model, "realtime")
    q = model.home
    hold = allocator.solve(q, np.zeros(4), np.array(model.gravity(q).full()).ravel())
    print(
        "home:",
        hold.message,
        "tensions",
        hold.tensions.round(2),
        "N, P",
        round(hold.pressure),
        "Pa",
    )

    ref = make_reference("circle")
    q_r, dq_r, ddq_r = ref(2.5)
    w = np.array(model.inverse_dynamics(q_r, dq_r, ddq_r).full()).ravel()
    on_circle = allocator.solve(q_r, dq_r, w)
    print("circle at t = 2.5 s:", on_circle.message, "theta", on_circle.theta.round(4), "rad")
    return {"hold": hold, "circle": on_circle}


if __name__ == "__main__":
    main()
