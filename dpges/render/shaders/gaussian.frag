// Sort-free, transmittance-modulated Gaussian splat (dpges/kernels/splat.py is the reference):
// alpha = opac exp(-0.5 d^T conic d), d = pixel centre - mean, kept iff alpha >= 1/255 and the
// pixel is inside the square box |d| <= r; t_s = T_m, m = #{j < K : D~_j <= depth};
// adds (t_s alpha c, t_s alpha) to the accumulation (additive blending, depth test on, no
// depth write: the culling indicator).
flat in vec3 v_col;
flat in vec3 v_conic;
flat in float v_opac;
flat in vec2 v_mean;
flat in float v_depth;
flat in float v_r;

uniform highp sampler2D u_dt;
uniform highp sampler2D u_dt2;

layout(location = 0) out vec4 o_acc;

void main() {
    vec2 d = gl_FragCoord.xy - v_mean;
    if (abs(d.x) > v_r || abs(d.y) > v_r) discard;
    float power = -0.5 * (v_conic.x * d.x * d.x + 2.0 * v_conic.y * d.x * d.y + v_conic.z * d.y * d.y);
    float alpha = v_opac * exp(power);
    if (!(alpha >= DP_MIN_ALPHA)) discard;
    float t = 1.0;
#if DP_NUM_LAYERS > 1
    vec4 dt = texelFetch(u_dt, ivec2(gl_FragCoord.xy), 0);
    if (v_depth >= dt.x) t = dt.z;
#if DP_NUM_LAYERS > 2
    if (v_depth >= dt.y) t = dt.w;
#if DP_NUM_LAYERS > 3
    vec4 dt2 = texelFetch(u_dt2, ivec2(gl_FragCoord.xy), 0);
    if (v_depth >= dt2.x) t = dt2.y;
#endif
#endif
#endif
    o_acc = vec4(t * alpha * v_col, t * alpha);
}
