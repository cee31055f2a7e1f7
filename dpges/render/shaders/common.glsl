// Shared by every DP-GES program (desktop GL 3.3 core and WebGL2 / GLSL ES 3.00).
// The loader prepends: the #version / precision header of its target, the constants of
// dpges/kernels/constants.py as DP_* defines, and the program's own defines
// (DP_NUM_LAYERS, DP_SH_VEC4, DP_SB_LOBES, DP_NCOL).
//
// Conventions (docs/METHOD.md): camera = world->camera, OpenCV axes (+z forward); image
// pixel (i, j) has its centre at (i + 0.5, j + 0.5). Every render target stores image row j
// in framebuffer row j, so gl_FragCoord.xy IS the image pixel centre and no flip happens
// before the final display pass.

// Depth key q(z): log depth in [0, 1), quantised to 2^-22 steps. The same q goes to
// gl_FragDepth (24-bit buffers convert such values exactly and in order), into the layer key
// texture and into the Gaussians' window depth, so the hardware depth test and the shader's
// lexicographic (q, id) comparison agree exactly. Two surfels closer than a step (relative
// depth ~ 1.6e-6 for far/near = 1000) tie and are ordered by id.
#define DP_KEY_STEPS 4194304.0
#define DP_KEY_MAX 0.99999976158
#define DP_BIG 3.0e38

uniform vec2 u_depth_map;  // (ln near, 1 / ln(far / near))

float depth_key(float z) {
    float q = clamp((log(z) - u_depth_map.x) * u_depth_map.y, 0.0, DP_KEY_MAX);
    return floor(q * DP_KEY_STEPS) / DP_KEY_STEPS;
}
