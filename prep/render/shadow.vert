// prep/render/shadow.vert: the shadow pass, world-space vertices (as mesh.vert's) into the key
// light's orthographic clip space, depth only (depth.frag). Its own shader, not mesh.vert with a
// light matrix: nothing of the camera's (stereo instancing, clip planes) reaches the light.
//
// In:  in_position (m, world); u_shadow_view_proj, world -> the light's clip space (the
//      renderer's fit of the scene, prep.render.renderer.Renderer._shadow_pass).
// Out: gl_Position.

in vec3 in_position;

uniform mat4 u_shadow_view_proj;

void main() {
    gl_Position = u_shadow_view_proj * vec4(in_position, 1.0);
}
