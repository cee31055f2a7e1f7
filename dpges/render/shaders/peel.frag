// Peel pass k (0-based u_layer): the fragment of the pixel-centre ray with the surfel, kept
// only when it follows layer k-1 in the lexicographic (depth key, id) order; the depth test
// (GL_LESS, surfels drawn in ascending id) keeps the smallest survivor. Docs: docs/METHOD.md.
flat in vec3 v_tu;
flat in vec3 v_tv;
flat in vec3 v_tw;
flat in vec3 v_col;
flat in float v_eps;
flat in float v_id;

uniform highp sampler2D u_prev_key;  // layer k-1 key (unused for k = 0)
uniform int u_layer;
uniform float u_w;                   // opacity modulation: A = min(1, w G)
uniform float u_near;

layout(location = 0) out vec4 o_col;  // (c.rgb, A)
layout(location = 1) out vec4 o_key;  // (q, id + 1, z + eps, T_k); id + 1 = 0 marks an empty layer

void main() {
    // Early out: nothing follows an empty layer, and nothing behind an opaque one (T_{k-1} = 0)
    // changes the result: its weights A T are 0, and k* (so d_cull) and the t_s thresholds the
    // Gaussians can reach are fixed already. The layer stays empty there.
    vec4 prev = vec4(0.0, 0.0, 0.0, 1.0);
    if (u_layer > 0) {
        prev = texelFetch(u_prev_key, ivec2(gl_FragCoord.xy), 0);
        if (prev.y == 0.0 || prev.w == 0.0) discard;
    }
    // 2DGS ray-splat intersection: k = x T_w - T_u, l = y T_w - T_v, p = k x l
    vec3 kk = gl_FragCoord.x * v_tw - v_tu;
    vec3 ll = gl_FragCoord.y * v_tw - v_tv;
    vec3 p = cross(kk, ll);
    if (p.z == 0.0) discard;
    float u = p.x / p.z;
    float v = p.y / p.z;
    float z = u * v_tw.x + v * v_tw.y + v_tw.z;
    float g = exp(-0.5 * (u * u + v * v));
    if (!(z >= u_near) || !(g >= DP_MIN_ALPHA)) discard;  // NaN fails both tests too
    float q = depth_key(z);
    float id1 = v_id + 1.0;
    if (u_layer > 0 && !(q > prev.x || (q == prev.x && id1 > prev.y))) discard;
    gl_FragDepth = q;
    float a = min(1.0, u_w * g);
    o_col = vec4(v_col, a);
    o_key = vec4(q, id1, z + v_eps, prev.w * (1.0 - a));
}
