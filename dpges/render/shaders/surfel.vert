// Surfel instance -> a quad over p +- CUTOFF t_u +- CUTOFF t_v (the surfel's own plane), plus
// the 2DGS ray-splat transform M = K [R t_u | R t_v | R p + t] (rows T_u, T_v, T_w) handed
// flat to the fragment stage, which intersects the pixel-centre ray exactly
// (dpges/kernels/projection.py, project_surfels). The instance index is the surfel id.
in vec4 a_g0;  // p.xyz, eps
in vec4 a_g1;  // t_u.xyz
in vec4 a_g2;  // t_v.xyz

flat out vec3 v_tu;
flat out vec3 v_tv;
flat out vec3 v_tw;
flat out vec3 v_col;
flat out float v_eps;
flat out float v_id;

void main() {
    vec2 corner = vec2(float(gl_VertexID & 1), float((gl_VertexID >> 1) & 1)) * 2.0 - 1.0;
    vec3 pc = (u_view * vec4(a_g0.xyz, 1.0)).xyz;
    v_id = float(gl_InstanceID);
    v_eps = a_g0.w;
    if (!(pc.z > u_near)) {  // centre at or behind the near plane: dropped, as the trainer does
        gl_Position = vec4(0.0, 0.0, 2.0, 1.0);
        v_tu = v_tv = v_tw = v_col = vec3(0.0);
        return;
    }
    mat3 rc = mat3(u_view);
    vec3 tu = rc * a_g1.xyz;
    vec3 tv = rc * a_g2.xyz;
    // K x = (fx x + cx z, fy y + cy z, z) for the three columns
    vec3 k0 = vec3(u_intr.x * tu.x + u_intr.z * tu.z, u_intr.y * tu.y + u_intr.w * tu.z, tu.z);
    vec3 k1 = vec3(u_intr.x * tv.x + u_intr.z * tv.z, u_intr.y * tv.y + u_intr.w * tv.z, tv.z);
    vec3 k2 = vec3(u_intr.x * pc.x + u_intr.z * pc.z, u_intr.y * pc.y + u_intr.w * pc.z, pc.z);
    v_tu = vec3(k0.x, k1.x, k2.x);
    v_tv = vec3(k0.y, k1.y, k2.y);
    v_tw = vec3(k0.z, k1.z, k2.z);
    v_col = primitive_colour(normalize(a_g0.xyz - u_campos));
    // homogeneous pixel position of the quad corner; clip z = w - near keeps every fragment
    // with view depth >= near / 2 (the fragment stage applies the exact near test)
    vec3 h = k2 + DP_CUTOFF * (corner.x * k0 + corner.y * k1);
    gl_Position = vec4(2.0 * h.x / u_size.x - h.z, 2.0 * h.y / u_size.y - h.z, h.z - u_near, h.z);
}
