// prep/render/mesh.vert: world-space vertices (prep pre-transforms every part by its node
// matrix, so one draw call covers all parts of a material) to clip space.
//
// In:  in_position (m, world), in_normal, in_tangent (glTF TANGENT), in_uv, in_color.
//      Attributes a mesh lacks read OpenGL's default (0, 0, 0, 1): a zero tangent, which
//      surface.glsl replaces by its fallback frame.
// Out: the same, interpolated, and gl_Position.
//
// PREP_STEREO (defined by the renderer for its stereo programs): instanced stereo. Every draw
// call has two instances, one per eye (in_eye 0 left, 1 right: a per-instance attribute rather
// than gl_InstanceID, which drivers list as an attribute at location -1 that moderngl's vertex
// arrays then trip over with GL_INVALID_VALUE), into one double-wide
// target: each eye's clip position is squeezed into its half of the clip volume,
// x' = x / 2 -+ w / 2, and gl_ClipDistance[0] cuts what the eye's own frustum would have
// cut at its inner edge (x <= w for the left eye, x >= -w for the right one), so each half
// holds exactly that eye's picture. One pass over the geometry for both eyes (GL 3.3 core:
// no viewport arrays needed).

in vec3 in_position;
in vec3 in_normal;
in vec4 in_tangent;
in vec2 in_uv;
in vec4 in_color;

#ifdef PREP_STEREO
uniform mat4 u_view_projs[2];                // left, right eye
in float in_eye;                             // per instance: 0 left, 1 right
flat out int v_view;                         // the eye, for surface.glsl's u_eye
out float gl_ClipDistance[1];
#else
uniform mat4 u_view_proj;
#endif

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
#ifdef PREP_STEREO
    v_view = int(in_eye + 0.5);
    vec4 c = u_view_projs[v_view] * vec4(in_position, 1.0);
    float side = v_view == 0 ? -1.0 : 1.0;
    gl_ClipDistance[0] = c.w + side * c.x;
    gl_Position = vec4(0.5 * c.x + side * 0.5 * c.w, c.yzw);
#else
    gl_Position = u_view_proj * vec4(in_position, 1.0);
#endif
}
