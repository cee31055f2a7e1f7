"""GLSL (3.30 core) of the synthetic-scene renderer.

One shading function (:data:`SHADING`) is shared by the view pass and the point-colour pass,
so the initial cloud's colours are exactly the rendered surface's diffuse colours.

Shading model (linear RGB, clamped to [0, 1]):
``c = albedo * (ambient(n_z) + I1 max(n.l1, 0) + I2 max(n.l2, 0)) + ks I1 max(n.h, 0)^shininess``
with ``h = normalize(l1 + v)`` (Blinn-Phong; the specular term is the only view-dependent one and is
dropped for the point colours).
"""

SHADING = """
uniform int u_mat;
uniform vec3 u_col_a;
uniform vec3 u_col_b;
uniform vec3 u_col_c;
uniform float u_freq;
uniform float u_ks;
uniform float u_shininess;
uniform int u_two_sided;
uniform uint u_seed;
uniform vec3 u_light_dir;
uniform vec3 u_fill_dir;

// 32-bit integer mixer (xor-shift-multiply); integer maths so every GPU gives the same bits.
uint mix32(uint x) {
    x ^= x >> 16u; x *= 0x7feb352du;
    x ^= x >> 15u; x *= 0x846ca68bu;
    x ^= x >> 16u;
    return x;
}

float hash3(ivec3 c) {
    uint h = mix32(uint(c.x) ^ mix32(uint(c.y) ^ mix32(uint(c.z) ^ u_seed)));
    return float(h >> 8u) * (1.0 / 16777216.0);
}

// Trilinear value noise in [0, 1] with a smoothstep fade.
float value_noise(vec3 p) {
    vec3 i = floor(p);
    vec3 f = p - i;
    vec3 w = f * f * (3.0 - 2.0 * f);
    ivec3 c = ivec3(i);
    float n000 = hash3(c);
    float n100 = hash3(c + ivec3(1, 0, 0));
    float n010 = hash3(c + ivec3(0, 1, 0));
    float n110 = hash3(c + ivec3(1, 1, 0));
    float n001 = hash3(c + ivec3(0, 0, 1));
    float n101 = hash3(c + ivec3(1, 0, 1));
    float n011 = hash3(c + ivec3(0, 1, 1));
    float n111 = hash3(c + ivec3(1, 1, 1));
    return mix(mix(mix(n000, n100, w.x), mix(n010, n110, w.x), w.y),
               mix(mix(n001, n101, w.x), mix(n011, n111, w.x), w.y), w.z);
}

float fbm(vec3 p) {
    float s = 0.0;
    float a = 0.5;
    for (int k = 0; k < 4; ++k) {
        s += a * value_noise(p);
        p = p * 2.03 + vec3(17.1, 5.3, 11.7);
        a *= 0.5;
    }
    return s / 0.9375;
}

float checker2(vec2 p) { vec2 c = floor(p); return mod(c.x + c.y, 2.0); }
float checker3(vec3 p) { vec3 c = floor(p); return mod(c.x + c.y + c.z, 2.0); }

vec3 albedo(vec3 q) {
    if (u_mat == 0) {            // ground: checker x low-frequency mottling x fine grain
        vec3 c = mix(u_col_a, u_col_b, checker2(q.xy * u_freq));
        float mottle = fbm(q * 2.5);
        float grain = value_noise(q * u_freq * 5.0);
        float ring = step(0.5, fract(length(q.xy) * 2.0));
        return c * (0.6 + 0.55 * mottle) * (0.8 + 0.3 * grain) * (0.9 + 0.1 * ring);
    } else if (u_mat == 1) {     // box: three-colour diagonal stripes with a checker overlay
        float s = fract(dot(q, vec3(0.8, 0.45, 0.4)) * u_freq);
        vec3 c = s < 0.34 ? u_col_a : (s < 0.67 ? u_col_b : u_col_c);
        return c * (0.65 + 0.35 * checker3(q * u_freq * 0.6 + 0.25));
    } else if (u_mat == 2) {     // noise sphere: fbm colour ramp with bright speckles
        float n = clamp(fbm(q * u_freq) * 1.4 - 0.2, 0.0, 1.0);
        vec3 c = n < 0.5 ? mix(u_col_a, u_col_b, n * 2.0) : mix(u_col_b, u_col_c, n * 2.0 - 1.0);
        float spots = step(0.8, value_noise(q * u_freq * 4.0 + 3.7));
        return mix(c, vec3(0.95, 0.93, 0.85), spots);
    } else if (u_mat == 3) {     // glossy: smooth vertical gradient, so the highlight dominates
        float t = clamp(0.5 + 0.5 * normalize(q).z, 0.0, 1.0);
        return mix(u_col_b, u_col_a, t);
    } else if (u_mat == 5) {     // leaf: gradient, midrib and lateral veins, fine noise
        float x = q.x;
        float y = q.y;
        vec3 c = mix(u_col_a, u_col_b, x);
        float mid = 1.0 - smoothstep(0.03, 0.08, abs(y));
        float t = fract((x - 0.45 * abs(y)) * u_freq);
        float lat = (1.0 - smoothstep(0.0, 0.12, min(t, 1.0 - t))) * (1.0 - abs(y));
        float veins = max(mid, lat);
        return mix(c, u_col_c, 0.75 * veins) * (0.85 + 0.3 * value_noise(vec3(x * 40.0, y * 12.0, 0.5)));
    }
    return u_col_a * (0.85 + 0.3 * value_noise(q * 60.0));   // 4: plain (posts, wires, stem)
}

// n: unit normal already facing the viewer; v: unit vector to the viewer.
vec3 shade(vec3 n, vec3 q, vec3 v, bool with_specular) {
    vec3 a = albedo(q);
    vec3 ambient = mix(vec3(0.14, 0.13, 0.12), vec3(0.30, 0.32, 0.36), 0.5 + 0.5 * n.z);
    float d1 = max(dot(n, u_light_dir), 0.0);
    float d2 = max(dot(n, u_fill_dir), 0.0);
    vec3 c = a * (ambient + vec3(0.82, 0.78, 0.72) * d1 + vec3(0.18, 0.20, 0.26) * d2);
    if (with_specular && u_ks > 0.0 && d1 > 0.0) {
        vec3 h = normalize(u_light_dir + v);
        c += u_ks * pow(max(dot(n, h), 0.0), u_shininess) * vec3(1.0, 0.97, 0.92);
    }
    return clamp(c, 0.0, 1.0);
}
"""

VIEW_VERTEX = """
#version 330 core
in vec3 in_pos;
in vec3 in_nrm;
in vec3 in_loc;
uniform mat4 u_w2c;    // world -> OpenCV camera (x right, y down, z forward)
uniform mat4 u_proj;   // OpenCV camera -> GL clip space (pixel-exact, see render.py)
out vec3 v_pos;
out vec3 v_nrm;
out vec3 v_loc;
out float v_z;
void main() {
    vec4 pc = u_w2c * vec4(in_pos, 1.0);
    v_pos = in_pos;
    v_nrm = in_nrm;
    v_loc = in_loc;
    v_z = pc.z;   // view-space z, interpolated perspective-correctly
    gl_Position = u_proj * pc;
}
"""

VIEW_FRAGMENT = """
#version 330 core
in vec3 v_pos;
in vec3 v_nrm;
in vec3 v_loc;
in float v_z;
uniform vec3 u_cam_pos;
layout(location = 0) out vec4 f_color;   // rgb, alpha = 1 on covered samples
layout(location = 1) out vec4 f_depth;   // r = view-space z
layout(location = 2) out vec4 f_normal;  // xyz = world unit normal facing the camera
""" + SHADING + """
void main() {
    vec3 n = normalize(v_nrm);
    vec3 v = normalize(u_cam_pos - v_pos);
    if (u_two_sided != 0 && dot(n, v) < 0.0) n = -n;
    f_color = vec4(shade(n, v_loc, v, true), 1.0);
    f_depth = vec4(v_z, 0.0, 0.0, 1.0);
    f_normal = vec4(n, 1.0);
}
"""

POINT_VERTEX = """
#version 330 core
in vec3 in_nrm;
in vec3 in_loc;
uniform ivec2 u_grid;   // size of the output texture; point k goes to texel (k % W, k / W)
out vec3 v_nrm;
out vec3 v_loc;
void main() {
    int px = gl_VertexID % u_grid.x;
    int py = gl_VertexID / u_grid.x;
    gl_Position = vec4((float(px) + 0.5) / float(u_grid.x) * 2.0 - 1.0,
                       (float(py) + 0.5) / float(u_grid.y) * 2.0 - 1.0, 0.0, 1.0);
    v_nrm = in_nrm;
    v_loc = in_loc;
}
"""

POINT_FRAGMENT = """
#version 330 core
in vec3 v_nrm;
in vec3 v_loc;
layout(location = 0) out vec4 f_color;
""" + SHADING + """
void main() {
    vec3 n = normalize(v_nrm);
    f_color = vec4(shade(n, v_loc, n, false), 1.0);
}
"""

BOX_VERTEX = """
#version 330 core
void main() {
    // one triangle covering the viewport: (-1,-1), (3,-1), (-1,3)
    vec2 p = vec2(float((gl_VertexID & 1) << 2) - 1.0, float((gl_VertexID & 2) << 1) - 1.0);
    gl_Position = vec4(p, 0.0, 1.0);
}
"""

BOX_FRAGMENT = """
#version 330 core
uniform sampler2D u_src;   // supersampled image, u_factor x the output size
uniform int u_factor;
out vec4 f_color;
void main() {
    ivec2 base = ivec2(gl_FragCoord.xy) * u_factor;
    vec4 s = vec4(0.0);
    for (int j = 0; j < u_factor; ++j)
        for (int i = 0; i < u_factor; ++i)
            s += texelFetch(u_src, base + ivec2(i, j), 0);
    f_color = s / float(u_factor * u_factor);
}
"""
