// prep/render/lightloop.glsl: the one loop over the lights, included by ndf.frag, paint.frag
// and pbr.frag (an include line naming this file, which renderer.shader_source expands;
// moderngl would try to resolve one even inside a comment, so none is spelt out here).
//
// In:  the including shader's `struct Pixel` (what it computed once per pixel) and its
//          void shadeLight(inout vec3 Lo, Surface s, Pixel px, LightSample l)
//      declared above the include; surface.glsl's lights (at most MAX_LIGHTS, a #define the
//      renderer sets from prep.render.lights.MAX_LIGHTS).
// Out: lightLoop adds every light's shadeLight into Lo, in light order.
//
// A light is passed on only where it has a direction at P and N.L > 0: below the horizon it
// is skipped before H is formed. Where L = -V there is no half vector (and no reflection):
// l.hasH is false and l.H is not a direction; the shaders add their diffuse term at most.
// The shadow-casting light's l.Li carries its visibility from the shadow map (shadow.glsl's
// shadowVisibility, 1 for every other light): shadeLight sees the shadowed radiance.
void lightLoop(Surface s, Pixel px, inout vec3 Lo) {
    for (int i = 0; i < u_num_lights; ++i) {
        LightSample l;
        if (!lightAt(i, s.P, l.L, l.Li)) continue;
        l.NoL = dot(s.N, l.L);
        if (l.NoL <= 0.0) continue;
        l.Li *= shadowVisibility(i, s.P, s.N, l.L, l.NoL);
        vec3 h = l.L + s.V;
        l.hasH = dot(h, h) >= 1e-12;
        l.H = l.hasH ? normalize(h) : vec3(0.0);
        shadeLight(Lo, s, px, l);
    }
}
