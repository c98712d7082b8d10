// prep/render/fullscreen.vert: one triangle covering the viewport, for the tone-map pass.
// In: gl_VertexID 0..2. Out: v_st, texture coordinates of the resolved image.
out vec2 v_st;
void main() {
    vec2 p = vec2((gl_VertexID << 1) & 2, gl_VertexID & 2);
    v_st = p;
    gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}
