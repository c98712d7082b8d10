// prep/render/diffuse.frag: the benchmark's minimal shader, one line of shading: Lambert for
// the first light, to compare the paint shader's frame time against on the same card.
// (inversesqrt of at least 1e-20: no normalize of a zero vector, even here.)
in vec3 v_normal;
uniform vec4 u_light_vec[MAX_LIGHTS];
layout(location = 0) out vec4 o_color;
void main() { o_color = vec4(vec3(max(dot(v_normal * inversesqrt(max(dot(v_normal, v_normal), 1e-20)), u_light_vec[0].xyz), 0.0)), 1.0); }
