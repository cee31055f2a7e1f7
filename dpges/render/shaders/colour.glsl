// View-dependent colour of one primitive from its packed attributes (dpges/scene/pack.py):
// SH channel-major (DP_SH_VEC4 vec4s per channel), then DP_SB_LOBES spherical-beta lobes as
// (mu.xyz, e) and (rho.rgb, 0). c = max(0, 0.5 + SH(v)) (+ lobes: max(0, c0 + sum_k rho_k
// max(0, v.mu_k)^e_k)), v = normalize(p - campos): dpges/kernels/colour.py.

#if DP_NCOL > 0
in vec4 a_c0;
#endif
#if DP_NCOL > 1
in vec4 a_c1;
#endif
#if DP_NCOL > 2
in vec4 a_c2;
#endif
#if DP_NCOL > 3
in vec4 a_c3;
#endif
#if DP_NCOL > 4
in vec4 a_c4;
#endif
#if DP_NCOL > 5
in vec4 a_c5;
#endif
#if DP_NCOL > 6
in vec4 a_c6;
#endif
#if DP_NCOL > 7
in vec4 a_c7;
#endif
#if DP_NCOL > 8
in vec4 a_c8;
#endif
#if DP_NCOL > 9
in vec4 a_c9;
#endif
#if DP_NCOL > 10
in vec4 a_c10;
#endif
#if DP_NCOL > 11
in vec4 a_c11;
#endif
#if DP_NCOL > 12
in vec4 a_c12;
#endif

// lobe contribution rho max(0, v.mu)^e, written as exp(e ln x) on x > 0 as the reference does
#define DP_LOBE(MU, RHO) { float ca = dot((MU).xyz, d); if (ca > 0.0) lobes += (RHO).rgb * exp((MU).w * log(ca)); }

vec3 primitive_colour(vec3 d) {
    float x = d.x, y = d.y, z = d.z;
    vec4 b0 = vec4(DP_SH_C0, -DP_SH_C1 * y, DP_SH_C1 * z, -DP_SH_C1 * x);
#if DP_SH_VEC4 == 1
    vec3 c = vec3(dot(b0, a_c0), dot(b0, a_c1), dot(b0, a_c2));
#else
    float xx = x * x, yy = y * y, zz = z * z;
    float xy = x * y, yz = y * z, xz = x * z;
    vec4 b1 = vec4(DP_SH_C2_0 * xy, DP_SH_C2_1 * yz, DP_SH_C2_2 * (2.0 * zz - xx - yy), DP_SH_C2_3 * xz);
    vec4 b2 = vec4(DP_SH_C2_4 * (xx - yy), DP_SH_C3_0 * y * (3.0 * xx - yy), DP_SH_C3_1 * xy * z,
                   DP_SH_C3_2 * y * (4.0 * zz - xx - yy));
#if DP_SH_VEC4 == 3
    vec3 c = vec3(dot(b0, a_c0) + dot(b1, a_c1) + dot(b2, a_c2),
                  dot(b0, a_c3) + dot(b1, a_c4) + dot(b2, a_c5),
                  dot(b0, a_c6) + dot(b1, a_c7) + dot(b2, a_c8));
#else
    vec4 b3 = vec4(DP_SH_C3_3 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy), DP_SH_C3_4 * x * (4.0 * zz - xx - yy),
                   DP_SH_C3_5 * z * (xx - yy), DP_SH_C3_6 * x * (xx - 3.0 * yy));
    vec3 c = vec3(dot(b0, a_c0) + dot(b1, a_c1) + dot(b2, a_c2) + dot(b3, a_c3),
                  dot(b0, a_c4) + dot(b1, a_c5) + dot(b2, a_c6) + dot(b3, a_c7),
                  dot(b0, a_c8) + dot(b1, a_c9) + dot(b2, a_c10) + dot(b3, a_c11));
#endif
#endif
    c = max(c + 0.5, 0.0);
#if DP_SB_LOBES > 0
    vec3 lobes = vec3(0.0);
#if DP_SH_VEC4 == 1
    DP_LOBE(a_c3, a_c4)
#if DP_SB_LOBES > 1
    DP_LOBE(a_c5, a_c6)
#endif
#if DP_SB_LOBES > 2
    DP_LOBE(a_c7, a_c8)
#endif
#if DP_SB_LOBES > 3
    DP_LOBE(a_c9, a_c10)
#endif
#elif DP_SH_VEC4 == 3
    DP_LOBE(a_c9, a_c10)
#if DP_SB_LOBES > 1
    DP_LOBE(a_c11, a_c12)
#endif
#endif
    c = max(c + lobes, 0.0);
#endif
    return c;
}
