"""Solid angle, vector irradiance and Spherical-Gaussian integral of a planar triangle (Float64).

Conventions
-----------
* ``a, b, c`` are the triangle's vertices *minus the receiver position* (world space
  ``mi.Vector3d``, not normalised, any winding, any scale).  Directions point from the receiver
  toward the triangle; results are in steradians (``sr``).
* Everything is Dr.Jit code (``dr.select``; the Python loops over 3 edges x 3 quarter-segments
  x ``pieces`` are unrolled at trace time; one symbolic ``dr.if_stmt`` skips the closed form of
  the SG integral where a whole SIMD packet takes the Jensen form, about 5 % of the rough floor's
  indirect pass, where 37 % of the integrals take it), so the functions can be called inside a
  symbolic ``dr.while_loop`` and on arrays of any width.  ``pieces`` is a trace-time constant.
* Degenerate input (zero area, sliver, coincident vertices, a vertex at the receiver, receiver in
  the triangle's plane) returns finite values >= 0; exactly coplanar input returns 0.
* The input is rescaled internally by the largest vertex distance, so results are invariant
  under scaling of the configuration.

SG integral scheme (ALGORITHM.md section 4.5, "zonal profile"): the SG profile
exp(lambda*(c - 1)), c = q.omega, is replaced by ``pieces`` least-squares linear pieces on the
triangle's own range [c_min, c_max] (nodes u_k = U (k/K)^2 in the drop variable, tail cut at
u_cut = 4/6/6/8 for K = 1/2/3/4), and that piecewise-linear zonal function is integrated
*exactly* by the fan (wedge) decomposition about the pole q (closed forms in atan2/asin).  The
pole is q = p, or q = -p when -p lies inside the triangle (result 0 there for lambda > 30).
When lambda*(c_max - c_min) < 0.1 the Jensen form Omega*exp(lambda*(p.Gamma/Omega - 1)) is
used instead (exact for lambda = 0, error <= (lambda*dc)^2/8).

Edge azimuths are computed from the arc parameter of each vertex relative to the edge's closest
point to the pole (tan(beta) = tan(s)/sin(theta_min)), which stays well defined when the pole
lies on the edge's great circle (m = 0); edges touching the pole are skipped.

Measured accuracy of ``sg_triangle_integral`` (relative error where S > 1e-4*Omega, against an
independent float64 2-D quadrature over the planar triangle, tests/test_triangle.py; 1200 random
configurations, seed 2, 1021 above the threshold: triangles of angular radius 0.005-1.2 rad at
distance 1e-2..1e2, tilted up to 57 deg, lambda log-uniform in [0.1, 1e4] plus 2 % lambda = 0,
lobe axis inside the triangle (half) or 0.1-5 lobe radii outside it):

    pieces   median    p90      p99      max
      1      2.7e-4    4.8 %    15 %     26 %
      2      8.8e-5    0.79 %   3.8 %    7.0 %
      3      4.0e-5    0.25 %   0.85 %   1.5 %      (default)
      4      2.5e-5    0.10 %   0.33 %   0.61 %

(seed 3: K = 3 p90 0.25 %, max 1.7 %; K = 4 max 0.60 %).  The largest errors occur where the lobe
sits just outside the triangle (S ~ 1e-3 Omega).  lambda = 0 gives the solid angle to ~1e-15.
The band integrals use cancellation-free antiderivatives of (1 - g) and (1 - g^2), so float64
round-off stays small even where the three wedges cancel (long thin triangles): result spread
under rescaling of the input <= 1e-8 relative on the random set (1e-7 on values < 1e-19 Omega),
<= 2e-3 for a sliver of aspect ratio 1e8 with lambda = 1e5 and the lobe just off it.
Throughput (llvm_ad_rgb, 2 shared CPU cores, 1e6 lanes, warm): K = 1/2/3/4 -> 4.2/2.8/2.4/1.9
million integrals per second; the K = 3 kernel is ~7900 IR ops and compiles in ~1.2 s.
"""
import drjit as dr
import mitsuba as mi

from .sg import expm1_stable

_PI = 3.141592653589793
_HP = 0.5 * _PI
_TWO_PI = 2.0 * _PI
_UCUT = {1: 4.0, 2: 6.0, 3: 6.0, 4: 8.0}
_USMALL = 0.1          # Jensen shortcut threshold on lambda*(c_max - c_min)
_POLE_EPS = 1e-12      # |q x X^| below this: the vertex is on the pole, skip its two edges
_ANTI_LAMBDA = 30.0    # -p inside and lambda above this: S < 2 pi e^-30, return 0

__all__ = ["solid_angle", "vector_irradiance", "sg_triangle_integral"]


def _safe_unit(v):
    n = dr.norm(v)
    return v * dr.select(n > 0, dr.rcp(n), 0.0), n


class _Tri:
    """Shared per-triangle quantities: rescaled, CCW-oriented vertices, edge normals, Omega."""

    def __init__(self, a, b, c):
        a, b, c = mi.Vector3d(a), mi.Vector3d(b), mi.Vector3d(c)
        la, lb, lc = dr.norm(a), dr.norm(b), dr.norm(c)
        s = dr.maximum(dr.maximum(la, lb), lc)
        inv = dr.select(s > 0, dr.rcp(s), 0.0)
        a, b, c = a * inv, b * inv, c * inv
        la, lb, lc = la * inv, lb * inv, lc * inv
        # triple product from world-space edge vectors (ALGORITHM 4.3 item 4)
        tri = dr.dot(dr.cross(b - a, c - a), a)
        flip = tri < 0
        b, c = dr.select(flip, c, b), dr.select(flip, b, c)
        lb, lc = dr.select(flip, lc, lb), dr.select(flip, lb, lc)
        tri = dr.abs(tri)
        den = la * lb * lc + dr.dot(a, b) * lc + dr.dot(a, c) * lb + dr.dot(b, c) * la
        self.valid = tri > 0
        self.omega = dr.select(self.valid, 2.0 * dr.atan2(tri, den), 0.0)
        self.V = (a, b, c)
        self.L = (la, lb, lc)
        self.U = tuple(v * dr.select(l > 0, dr.rcp(l), 0.0) for v, l in zip(self.V, self.L))
        self.n, self.gamma = [], []
        for i in range(3):
            X, Y = self.V[i], self.V[(i + 1) % 3]
            cr = dr.cross(X, Y - X)           # = X x Y, better conditioned for short edges
            n, ln = _safe_unit(cr)
            self.n.append(n)
            self.gamma.append(dr.atan2(ln, dr.dot(X, Y)))

    def gamma_vec(self):
        g = 0.5 * (self.gamma[0] * self.n[0] + self.gamma[1] * self.n[1] + self.gamma[2] * self.n[2])
        return dr.select(self.valid, g, 0.0)


def solid_angle(a, b, c):
    """Solid angle [sr] of the planar triangle (x+a, x+b, x+c) seen from x (Van Oosterom-Strackee).

    a, b, c: mi.Vector3d vertex-minus-receiver vectors (any scale, any winding). Returns
    mi.Float64 >= 0 (0 for degenerate or exactly coplanar input)."""
    return _Tri(a, b, c).omega


def vector_irradiance(a, b, c):
    """Gamma = int_Omega omega d(omega) [sr] (Lambert's polygon formula, 1/2 sum gamma_e n_e).

    Oriented toward the triangle whatever the winding; |Gamma| <= Omega. Returns mi.Vector3d."""
    return _Tri(a, b, c).gamma_vec()


def _t_of_g(g, w, m):
    """Canonical parameter t in [0, pi/2] where g_m(t) = g (w = 1 - g^2 given separately)."""
    x = dr.select(w > 0, m * dr.maximum(g, 0.0) * dr.rsqrt(dr.maximum(w, 1e-300)), 1.0)
    x = dr.select(g > 0, x, 0.0)
    return dr.asin(dr.clip(x, 0.0, 1.0))


def sg_triangle_integral(a, b, c, axis, sharpness, pieces=3):
    """S = int over the triangle's solid angle of exp(sharpness*(omega.axis - 1)) d(omega) [sr].

    a, b, c: mi.Vector3d vertex-minus-receiver vectors (any scale/winding); axis: unit
    mi.Vector3d (direction from the receiver); sharpness: mi.Float64 >= 0; pieces: Python int
    1..4 (number of linear pieces of the zonal profile, trace-time constant). Returns
    mi.Float64 in [0, Omega]."""
    K = int(pieces)
    if not 1 <= K <= 4:
        raise ValueError("pieces must be 1..4")
    ucut = _UCUT[K]
    T = _Tri(a, b, c)
    p = mi.Vector3d(axis)
    lam = mi.Float64(sharpness)

    # ---- pole choice: q = -p when -p is inside the triangle --------------------------------
    hp = [dr.dot(T.n[e], p) for e in range(3)]
    anti = (hp[0] <= 0) & (hp[1] <= 0) & (hp[2] <= 0)
    sigma = dr.select(anti, -1.0, 1.0)
    q = p * sigma
    h = [hp[e] * sigma for e in range(3)]
    q_in = (h[0] >= 0) & (h[1] >= 0) & (h[2] >= 0)
    mq_in = (h[0] <= 0) & (h[1] <= 0) & (h[2] <= 0)

    # ---- per-vertex and per-edge geometry ---------------------------------------------------
    cv = [dr.dot(q, T.U[i]) for i in range(3)]                       # cos theta of vertices
    dv = [0.5 * dr.squared_norm(q - T.U[i]) for i in range(3)]       # 1 - cos theta, stable
    at_pole = [dr.norm(dr.cross(q, T.U[i])) < _POLE_EPS for i in range(3)]
    E = []
    for e in range(3):
        i, j = e, (e + 1) % 3
        X, Y, n = T.V[i], T.V[j], T.n[e]
        rho = dr.norm(dr.cross(q, n))                  # cos theta_min of the great circle
        ah = dr.abs(h[e])                              # sin theta_min
        m = ah * dr.rcp(dr.maximum(rho, 1e-15))        # tan theta_min
        sX, sY = dr.dot(q, dr.cross(X, n)), dr.dot(q, dr.cross(Y, n))   # ~ sin(arc from C)
        cXn, cYn = cv[i], cv[j]
        bX = dr.atan2(sX, ah * dr.dot(q, X))           # azimuth about q, from C, along X->Y
        bY = dr.atan2(sY, ah * dr.dot(q, Y))
        db = bY - bX
        db = dr.select(db < -_HP, db + _TWO_PI, dr.maximum(db, 0.0))
        on_c = (sX <= 0) & (sY >= 0) & (cXn + cYn > 0)
        on_ac = (sX >= 0) & (sY <= 0) & (cXn + cYn < 0)
        ok = T.valid & ~(at_pole[i] | at_pole[j]) & (dr.norm(n) > 0)
        E.append(dict(m=m, rho=rho, ah=ah, psi0=_HP + bX, db=db, on_c=on_c, on_ac=on_ac,
                      ok=ok, sgn=dr.select(h[e] >= 0, 1.0, -1.0)))

    # ---- range [c_min, c_max] of q.omega over T --------------------------------------------
    big = mi.Float64(4.0)
    d_max = dr.minimum(dr.minimum(dv[0], dv[1]), dv[2])
    c_min = dr.minimum(dr.minimum(cv[0], cv[1]), cv[2])
    for ed in E:
        d_edge = ed["ah"] * ed["ah"] * dr.rcp(1.0 + ed["rho"])      # 1 - rho, stable
        d_max = dr.minimum(d_max, dr.select(ed["on_c"], d_edge, big))
        c_min = dr.minimum(c_min, dr.select(ed["on_ac"], -ed["rho"], big))
    d_max = dr.select(q_in, 0.0, d_max)
    c_min = dr.select(mq_in, -1.0, c_min)
    span = dr.maximum((1.0 - c_min) - d_max, 0.0)
    lspan = lam * span

    # ---- Jensen shortcut ---------------------------------------------------------------------
    G = T.gamma_vec()
    Gu, Gn = _safe_unit(G)
    r = Gn * dr.select(T.omega > 0, dr.rcp(T.omega), 0.0)
    e_j = -lam * (0.5 * r * dr.squared_norm(Gu - p) + dr.maximum(1.0 - r, 0.0))
    S_jensen = T.omega * dr.exp(e_j)

    e_hi = dr.select(anti, -lam * (1.0 + c_min), -lam * d_max)       # log of the peak value

    # ---- the closed form where the Jensen form does not hold (a real branch: a packet whose
    # lanes all take the Jensen form skips it) -------------------------------------------------
    def closed_form():
        # piecewise-linear profile in c (nodes k = 0..K, descending drop order)
        lam_s = dr.maximum(lam, 1e-300)
        ilam = dr.rcp(lam_s)
        U = dr.minimum(lspan, ucut)
        uk = [U * ((k / K) ** 2) for k in range(K + 1)]
        ck, wk = [], []
        for k in range(K + 1):
            dk = d_max + uk[k] * ilam                                   # 1 - c_k when sigma = +1
            c_pos = 1.0 - dk
            c_neg = c_min + uk[k] * ilam
            c_k = dr.select(anti, c_neg, c_pos)
            ck.append(c_k)
            wk.append(dr.select(anti, (1.0 - c_neg) * (1.0 + c_neg), dk * (2.0 - dk)))  # 1 - c_k^2
        coef = []   # per piece: alpha, beta, gamma of Phi_j(c) on its band, P_j below it
        for j in range(K):
            d = U * ((2 * j + 1) / (K * K))
            small = d < 1e-2
            M0 = -expm1_stable(-d)
            M1 = M0 - d * (1.0 - M0)
            ds = dr.select(small, 1.0, d)
            Bc = 12.0 * (M1 - 0.5 * M0 * d) / (ds * ds * ds)
            Ac = (M0 - 0.5 * Bc * d * d) / ds
            Bs = -1.0 + d * (0.5 + d * (-0.15 + d * (1.0 / 30.0)))
            As = 1.0 + d * d * (-1.0 / 12.0 + d * (1.0 / 30.0 - d * (1.0 / 120.0)))
            A = dr.select(small, As, Ac)
            B = dr.select(small, Bs, Bc)
            base = dr.exp(e_hi - uk[j])
            c_top = dr.select(anti, ck[j + 1], ck[j])        # upper end of the band in c
            d_top = dr.select(anti, 1.0 - ck[j + 1], d_max + uk[j] * ilam)   # 1 - c_top, stable
            v_top = dr.select(anti, d, 0.0)                  # drop v at c_top
            # on the band F(c) = ftop - bb*w, w = c_top - c, so Phi_j(c) = ftop*w - bb/2*w^2
            bb = -base * B * lam * sigma                     # dF/dc
            ftop = base * (A + B * v_top)
            coef.append((ftop, -0.5 * bb, d_top, 1.0 + c_top, base * M0 * ilam))

        # wedges
        total = mi.Float64(0.0)
        for ed in E:
            m = ed["m"]
            m2 = m * m
            Mm = dr.sqrt(1.0 + m2)
            mM = m * dr.rcp(Mm)
            Tp = [_t_of_g(ck[k], wk[k], m) for k in range(K + 1)]     # quarters with cos = +g
            Tm = [_t_of_g(-ck[k], wk[k], m) for k in range(K + 1)]    # quarters with cos = -g
            psi0 = ed["psi0"]
            psi1 = psi0 + ed["db"]
            k0 = dr.floor(psi0 * (1.0 / _HP))
            wsum = mi.Float64(0.0)
            for s in range(3):
                kk = k0 + s
                base_psi = kk * _HP
                lo = dr.maximum(psi0, base_psi)
                hi = dr.minimum(psi1, base_psi + _HP)
                act = hi > lo
                xl = dr.clip(lo - base_psi, 0.0, _HP)
                xh = dr.clip(hi - base_psi, 0.0, _HP)
                qm = kk - 4.0 * dr.floor(kk * 0.25)
                odd = (qm == 1.0) | (qm == 3.0)
                neg = qm >= 2.0
                gs = dr.select(neg, -1.0, 1.0)
                ta = dr.select(odd, _HP - xh, xl)
                tb = dr.select(odd, _HP - xl, xh)
                tb = dr.select(act, tb, ta)
                # per node: t, K1 = int (1 - g) dt, K2 = int (1 - g^2) dt (antiderivatives in
                # cancellation-free atan2 forms)
                tau, K1, K2 = [], [], []
                for k in range(K + 1):
                    t = dr.clip(dr.select(neg, Tm[k], Tp[k]), ta, tb)
                    st, ct = dr.sincos(t)
                    R = dr.sqrt(m2 + st * st)
                    K1.append(dr.atan2(-m2 * ct, (st + R) * (ct * ct + R * st)))
                    K2.append(mM * dr.atan2(Mm * st, m * ct))
                    tau.append(t)
                # orientation of the band in t: node j is at the larger t iff sigma*gs > 0
                fl = dr.select((sigma * gs) > 0, 1.0, -1.0)
                seg = mi.Float64(0.0)
                for j in range(K):
                    ftop, hb, d_top, p_top, P = coef[j]
                    # w = c_top - gs*g = s1*(1 - g) + e0
                    e0 = dr.select(neg, p_top, -d_top)
                    s1 = gs
                    dt_ = tau[j] - tau[j + 1]
                    A1 = K1[j] - K1[j + 1]
                    A2 = 2.0 * A1 - (K2[j] - K2[j + 1])      # int (1 - g)^2
                    Iw = s1 * A1 + e0 * dt_
                    Iw2 = A2 + 2.0 * s1 * e0 * A1 + e0 * e0 * dt_
                    band = ftop * Iw + hb * Iw2
                    t_c0 = dr.select(anti, tau[j], tau[j + 1])           # t of the band's lower c
                    const = dr.select(neg, tb - t_c0, t_c0 - ta)
                    seg += fl * band + P * const
                wsum += dr.select(act, seg, 0.0)
            total += dr.select(ed["ok"], ed["sgn"] * wsum, 0.0)

        return total

    jensen = lspan < _USMALL
    vanishing = anti & (lam > _ANTI_LAMBDA)
    total = dr.if_stmt((), ~jensen & ~vanishing & T.valid, closed_form, lambda: mi.Float64(0.0))
    S = dr.select(jensen, S_jensen, dr.clip(total, 0.0, T.omega * dr.exp(e_hi)))
    S = dr.select(vanishing, 0.0, S)
    return dr.select(T.valid, S, 0.0)
