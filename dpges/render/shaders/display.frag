// Final pass: C = (C_s + C_G) / (1 + W_G) (dpges/kernels/composite.py), or one of the viewer's
// inspection maps. u_flip = 1 draws image row 0 at the top of a window.
uniform highp sampler2D u_acc;
uniform highp sampler2D u_dt;
uniform highp sampler2D u_dt2;
uniform highp sampler2D u_layer_col;
uniform highp sampler2D u_layer_key;
// DP_DISPLAY_MODE: 0 colour, 1 one peeled layer, 2 transmittance T_K, 3 depth of the chosen
// layer, 4 layer count (compiled in: a CPU rasteriser runs every branch of a runtime switch)
uniform int u_flip;
uniform vec3 u_bg;
uniform vec2 u_depth_range;  // near, far of the depth display

layout(location = 0) out vec4 o_col;

void main() {
    ivec2 px = ivec2(gl_FragCoord.xy);
    if (u_flip == 1) px.y = textureSize(u_acc, 0).y - 1 - px.y;
    vec3 c;
#if DP_DISPLAY_MODE == 0
    vec4 acc = texelFetch(u_acc, px, 0);
    c = acc.rgb / (1.0 + acc.a);
#elif DP_DISPLAY_MODE == 1
    vec4 lc = texelFetch(u_layer_col, px, 0);
    float a = texelFetch(u_layer_key, px, 0).y > 0.0 ? lc.a : 0.0;
    c = a * lc.rgb + (1.0 - a) * u_bg;
#elif DP_DISPLAY_MODE == 2
    c = vec3(texelFetch(u_dt2, px, 0).z);
#elif DP_DISPLAY_MODE == 3
    vec4 key = texelFetch(u_layer_key, px, 0);
    float z = exp(key.x / u_depth_map.y + u_depth_map.x);  // view depth from the depth key
    float s = key.y > 0.0 ? clamp((z - u_depth_range.x) / (u_depth_range.y - u_depth_range.x), 0.0, 1.0) : 1.0;
    c = vec3(1.0 - s);
#else
    c = vec3(texelFetch(u_dt2, px, 0).w / float(DP_NUM_LAYERS));
#endif
    o_col = vec4(c, 1.0);
}
