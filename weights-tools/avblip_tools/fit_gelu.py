"""Fit the polynomial behind the Rust engine's vectorized GELU (`ops::gelu`).

    python -m avblip_tools.fit_gelu        # prints the Rust coefficient table

GELU(x) = x·Φ(x). With a = |x| and Q(a) = Φ(−a) = erfc(a/√2)/2, both signs are

    GELU(x) = max(x, 0) − a·Q(a),

and Q is written as

    Q(a) = t · exp(−a²/2 + R(u)),   t = 1 / (1 + C·a),   u = 2t − 1 = (1 − C·a) / (1 + C·a),

the shape of the classical Chebyshev erfc approximations: as a runs over
[0, ∞), u runs over (−1, 1] and R is smooth there, so one polynomial covers
every input with one division and one exp. Near zero, where most
activations are, a polynomial is more exact (≤ 1 ulp against 4): for
|x| ≤ 1, with s = x²,

    GELU(x) = x/2 + s·P(s),   P(s) = erf(x/√2) / (2x),

P even in x and fitted the same way on s ∈ [0, 1]. (In u rather than t the monomial
coefficients stay below 1.1, so Horner's rule in f32 loses little.) R is
fitted here by least squares on Chebyshev nodes in u against mpmath's erfc
at 40 digits; the Rust test `gelu_is_within_its_bound` measures the f32
evaluation against the f64 formula.
"""

import mpmath as mp
import numpy as np

C = 0.5
DEGREE = 12
# t > T_MIN is a < (1/T_MIN − 1)/C = 64: far past where Q underflows f32 (a ≈ 13.2).
T_MIN = 0.03
NEAR_DEGREE = 6
NEAR_S = 1.0


def r_target(u):
    t = (u + 1) / 2
    a = (1 / t - 1) / C
    q = mp.erfc(a / mp.sqrt(2)) / 2
    return mp.log(q / t) + a * a / 2


def p_target(s):
    x = mp.sqrt(s)
    return mp.erf(x / mp.sqrt(2)) / (2 * x)


def fit_near(nodes=300):
    mp.mp.dps = 40
    k = np.arange(nodes)
    ss = NEAR_S * (0.5 - 0.5 * np.cos(np.pi * (k + 0.5) / nodes))
    ys = np.array([float(p_target(mp.mpf(float(s)))) for s in ss])
    coef, *_ = np.linalg.lstsq(np.vander(ss, NEAR_DEGREE + 1, increasing=True), ys, rcond=None)
    return coef


def fit(nodes=400):
    mp.mp.dps = 40
    k = np.arange(nodes)
    us = -np.cos(np.pi * (k + 0.5) / nodes)
    us = us[(us + 1) / 2 > T_MIN]
    ys = np.array([float(r_target(mp.mpf(float(u)))) for u in us])
    coef, *_ = np.linalg.lstsq(np.vander(us, DEGREE + 1, increasing=True), ys, rcond=None)
    return coef


def table(name, doc, coef):
    print(f"/// {doc}")
    print(f"const {name}: [f32; {len(coef)}] = [")
    for c in coef:
        print(f"    {str(np.float32(c))},")  # the shortest decimal that rounds to this f32
    print("];")


def main():
    src = "weights-tools/avblip_tools/fit_gelu.py"
    table("GELU_R", f"`R(u)`, lowest degree first ({src}, C = {C}).", fit())
    table("GELU_P", f"`P(s)`, lowest degree first ({src}, s ≤ {NEAR_S}).", fit_near())


if __name__ == "__main__":
    main()
