"""A user-written allocation NLP: tensions close to a target given at each solve,
the two front cables balanced, the pressure kept low.

    python examples/custom_objective.py
"""

import casadi as ca
import numpy as np

from cpppms_ocp import CpppmsModel
from cpppms_ocp.allocation import AllocationNLP, Allocator


def main():
    model = CpppmsModel()
    nlp = AllocationNLP(model)
    target = nlp.parameter("target", 5, default=np.full(5, 80.0))  # N
    nlp.minimize(ca.sumsqr((nlp.T - target) / 10.0) + (nlp.P / 1e5) ** 4)
    nlp.subject_to(nlp.T[0] - nlp.T[1], lb=-5.0, ub=5.0)  # |T1 - T2| <= 5 N
    alloc = Allocator.from_nlp(nlp)  # not a QP (the quartic term): IPOPT
    q = model.home
    w = np.array(model.gravity(q).full()).ravel()
    res = alloc.solve(q, np.zeros(4), w, target=np.full(5, 60.0))
    print(res.summary())
    return res


if __name__ == "__main__":
    main()
