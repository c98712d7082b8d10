// prep/render/mesh.vert: world-space vertices (prep pre-transforms every part by its node
// matrix, so one draw call covers all parts of a material) to clip space.
//
// In:  in_position (m, world), in_normal, in_tangent (glTF TANGENT), in_uv, in_color.
//      Attributes a mesh lacks read OpenGL's default (0, 0, 0, 1): a zero tangent, which
//      surface.glsl replaces by its fallback frame.
// Out: the same, interpolated, and gl_Position.

in vec3 in_position;
in vec3 in_normal;
in vec4 in_tangent;
in vec2 in_uv;
in vec4 in_color;

uniform mat4 u_view_proj;

out vec3 v_position;
out vec3 v_normal;
out vec4 v_tangent;
out vec2 v_uv;
out vec4 v_color;

// The depth pre-pass and the shading pass run this same code: invariant makes their depths
// bit-identical, so the shading pass can test with GL_LEQUAL and write nothing twice.
invariant gl_Position;

void main() {
    v_position = in_position;
    v_normal = in_normal;
    v_tangent = in_tangent;
    v_uv = in_uv;
    v_color = in_color;
    gl_Position = u_view_proj * vec4(in_position, 1.0);
}
