// Gaussian instance -> an axis-aligned screen quad at the centre's depth (every fragment has
// the centre's depth key, so the depth test against the blend pass is the culling indicator
// 1[d_i < d_cull]). EWA projection with the frustum clamp, the 0.1 mip filter and its opacity
// compensation: dpges/kernels/projection.py, project_gaussians.
in vec4 a_g0;  // p.xyz, sigma
in vec4 a_g1;  // unit quaternion (w, x, y, z)
in vec4 a_g2;  // scales s.xyz

flat out vec3 v_col;
flat out vec3 v_conic;   // inverse of (Sigma2D + mip I): (a, b, c)
flat out float v_opac;   // sigma * coef
flat out vec2 v_mean;    // pixel coordinates
flat out float v_depth;  // view z of the centre
flat out float v_r;      // ceil(CUTOFF sqrt(lambda_max)): the trainer's square box

void cull() {
    gl_Position = vec4(0.0, 0.0, 2.0, 1.0);
    v_col = v_conic = vec3(0.0);
    v_opac = v_depth = v_r = 0.0;
    v_mean = vec2(0.0);
}

void main() {
    vec2 corner = vec2(float(gl_VertexID & 1), float((gl_VertexID >> 1) & 1)) * 2.0 - 1.0;
    vec3 pc = (u_view * vec4(a_g0.xyz, 1.0)).xyz;
    if (!(pc.z > u_near)) { cull(); return; }
    float fx = u_intr.x, fy = u_intr.y;
    float lim_x = DP_FRUSTUM_CLAMP * u_size.x / (2.0 * fx);
    float lim_y = DP_FRUSTUM_CLAMP * u_size.y / (2.0 * fy);
    float z = pc.z;
    float tx = clamp(pc.x / z, -lim_x, lim_x) * z;
    float ty = clamp(pc.y / z, -lim_y, lim_y) * z;
    // T = J Rc (2x3); rows t0, t1
    mat3 rc = mat3(u_view);
    vec3 j0 = vec3(fx / z, 0.0, -fx * tx / (z * z));
    vec3 j1 = vec3(0.0, fy / z, -fy * ty / (z * z));
    vec3 t0 = j0 * rc;  // row vector j0 times Rc
    vec3 t1 = j1 * rc;
    // Sigma2D = T R diag(s)^2 R^T T^T: with u_i = (R^T t_i) * s, a = u0.u0, b = u0.u1, c = u1.u1
    vec4 q = normalize(a_g1);  // unit already; renormalised after half-float storage
    float qw = q.x, qx = q.y, qy = q.z, qz = q.w;
    mat3 R = mat3(1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy + qw * qz), 2.0 * (qx * qz - qw * qy),
                  2.0 * (qx * qy - qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz + qw * qx),
                  2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy));
    vec3 u0 = (t0 * R) * a_g2.xyz;
    vec3 u1 = (t1 * R) * a_g2.xyz;
    float a = dot(u0, u0), b = dot(u0, u1), c = dot(u1, u1);
    float det0 = a * c - b * b;
    a += DP_MIP_FILTER;
    c += DP_MIP_FILTER;
    float det1 = a * c - b * b;
    if (!(det1 > 0.0)) { cull(); return; }
    float coef = sqrt(max(det0 / (det1 + 1e-6), 0.0) + 1e-6);
    float opac = max(a_g0.w, 0.0) * coef;
    if (!(opac >= DP_MIN_ALPHA)) { cull(); return; }  // G <= 1: no pixel reaches 1/255
    float mid = 0.5 * (a + c);
    float lam = mid + sqrt(max(mid * mid - det1, 0.0));
    float r = ceil(DP_CUTOFF * sqrt(max(lam, 0.0)));
    // alpha >= 1/255 needs d^T Sigma^-1 d <= t = 2 ln(255 opac): its bounding box is
    // sqrt(t a) x sqrt(t c) (a, c: the filtered covariance); the quad is the smaller box,
    // half a pixel larger so that every pixel centre on its edge is rasterised.
    float t = 2.0 * log(255.0 * opac);
    vec2 half_ext = min(vec2(r), sqrt(t * vec2(a, c))) + 0.5;
    v_mean = vec2(fx * pc.x / z + u_intr.z, fy * pc.y / z + u_intr.w);
    v_conic = vec3(c, -b, a) / det1;
    v_opac = opac;
    v_depth = z;
    v_r = r;
    v_col = primitive_colour(normalize(a_g0.xyz - u_campos));
    vec2 ndc = pixel_to_ndc(v_mean + corner * half_ext);
    gl_Position = vec4(ndc, 2.0 * depth_key(z) - 1.0, 1.0);
}
