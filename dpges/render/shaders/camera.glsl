// Camera uniforms of the vertex stages: the OpenCV pinhole of dpges/data/camera.py.
uniform mat4 u_view;    // world -> camera (column-major as GL stores it)
uniform vec4 u_intr;    // fx, fy, cx, cy in pixels
uniform vec2 u_size;    // W, H in pixels
uniform vec3 u_campos;  // camera centre, world
uniform float u_near;   // near plane (view z)

// Pixel coordinates -> clip position, image row j in framebuffer row j (common.glsl).
vec2 pixel_to_ndc(vec2 px) { return 2.0 * px / u_size - 1.0; }
