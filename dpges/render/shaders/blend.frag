// Blend pass: the DP_NUM_LAYERS peeled layers -> surfel composite, the packed
// transmittance/depth texture and the culling depth (dpges/kernels/peel.py is the reference):
//   A_k = min(1, w G_k) (0 for an empty layer), T_0 = 1, T_k = T_{k-1} (1 - A_k),
//   C_s = sum_k A_k T_{k-1} c_k + T_K C_b,
//   D~_k = running max of (D_k + eps_k) (+inf for an empty layer),
//   k* = first k with T_k = 0, else K; d_cull = D~_k* -> gl_FragDepth (1 when infinite).
uniform highp sampler2D u_col0;
uniform highp sampler2D u_key0;
#if DP_NUM_LAYERS > 1
uniform highp sampler2D u_col1;
uniform highp sampler2D u_key1;
#endif
#if DP_NUM_LAYERS > 2
uniform highp sampler2D u_col2;
uniform highp sampler2D u_key2;
#endif
#if DP_NUM_LAYERS > 3
uniform highp sampler2D u_col3;
uniform highp sampler2D u_key3;
#endif
uniform vec3 u_bg;

// Targets written (DP_BLEND_DT, DP_BLEND_DT2): the loader attaches only what a frame reads.
layout(location = 0) out vec4 o_acc;  // (C_s, 0): the Gaussian pass adds (t a c, t a)
#if DP_BLEND_DT
layout(location = 1) out vec4 o_dt;   // (D~_1, D~_2, T_1, T_2): the Gaussians' t_s lookup (K >= 2)
#endif
#if DP_BLEND_DT2
layout(location = 2) out vec4 o_dt2;  // (D~_3, T_3, T_K, n_layers): K = 4 lookups, display modes
#endif

float g_t = 1.0;
vec3 g_c = vec3(0.0);
float g_run = -DP_BIG;
float g_cull = DP_BIG;
bool g_found = false;
float g_n = 0.0;

void layer(vec4 col, vec4 key, out float d_adj, out float t_after) {
    bool ok = key.y > 0.0;
    float a = ok ? col.a : 0.0;
    g_c += a * g_t * col.rgb;
    g_t *= 1.0 - a;
    g_run = max(g_run, ok ? key.z : DP_BIG);  // key.z = D_k + eps_k
    d_adj = g_run;
    t_after = g_t;
    g_n += ok ? 1.0 : 0.0;
    if (!g_found && g_t == 0.0) { g_found = true; g_cull = g_run; }
}

void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    float d1 = DP_BIG, d2 = DP_BIG, d3 = DP_BIG, t1 = 1.0, t2 = 1.0, t3 = 1.0;
    layer(texelFetch(u_col0, px, 0), texelFetch(u_key0, px, 0), d1, t1);
#if DP_NUM_LAYERS > 1
    layer(texelFetch(u_col1, px, 0), texelFetch(u_key1, px, 0), d2, t2);
#endif
#if DP_NUM_LAYERS > 2
    layer(texelFetch(u_col2, px, 0), texelFetch(u_key2, px, 0), d3, t3);
#endif
#if DP_NUM_LAYERS > 3
    float d4, t4;
    layer(texelFetch(u_col3, px, 0), texelFetch(u_key3, px, 0), d4, t4);
#endif
    if (!g_found) g_cull = g_run;  // k* = K
    o_acc = vec4(g_c + g_t * u_bg, 0.0);
#if DP_BLEND_DT
    o_dt = vec4(d1, d2, t1, t2);
#endif
#if DP_BLEND_DT2
    o_dt2 = vec4(d3, t3, g_t, g_n);
#endif
    gl_FragDepth = g_cull >= DP_BIG ? 1.0 : depth_key(g_cull);
}
