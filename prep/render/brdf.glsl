// prep/render/brdf.glsl: the shading terms of prep's two study shaders, one function per term.
//
// In:  unit vectors in world space (N normal, T tangent, B bitangent, L to the light, V to the
//      eye, H half vector), dot products named NoL, NoV, NoH, VoH; radiance in linear RGB.
// Out: linear radiance (W sr^-1 m^-2 up to the lights' common scale) or unitless factors.
// The equations are those of prep/schema/PREP_materials_shading.md; prep/render/reference.py
// is the numpy twin of this file, laid out function by function in the same order.

const float PI = 3.14159265358979;

// Clamp N.V away from 0: the NDF term divides by it, and interpolated normals make it 0 or
// negative at silhouettes. 1e-4 keeps 1/(pi N.V) finite in float32; G_vGroove carries a
// factor N.V that cancels it again for the specular lobe.
const float MIN_NOV = 1e-4;
// Clamp V.H away from 0: G_vGroove divides by it. V.H = L.H >= 0 for unit L, V, so only
// L -> -V reaches 0, and that case is skipped before H is formed anyway.
const float MIN_VOH = 1e-4;
// pow(x, y) is undefined in GLSL for x < 0 and for x == 0, y <= 0: bases are clamped to
// [MIN_POW_BASE, 1]. The result stays 0 to float precision for any exponent > 4.
const float MIN_POW_BASE = 1e-8;
// Squared lengths below this are treated as zero vectors (never normalised).
const float MIN_LEN2 = 1e-20;

// The unit vector along v, or `fallback` where v has no direction.
vec3 safeNormalize(vec3 v, vec3 fallback) {
    float len2 = dot(v, v);
    return len2 > MIN_LEN2 ? v * inversesqrt(len2) : fallback;
}

// x^5 by multiplication: defined for every x, cheaper than pow().
float pow5(float x) {
    float x2 = x * x;
    return x2 * x2 * x;
}

// Schlick 1994, study (ndf): F = f + (1 - f)(1 - H.V)^5. cosTheta is clamped to [0, 1]:
// dot products of unit vectors overshoot 1 by rounding.
vec3 F_schlick(vec3 f0, float cosTheta) {
    return f0 + (1.0 - f0) * pow5(1.0 - clamp(cosTheta, 0.0, 1.0));
}

float F_schlickScalar(float f0, float cosTheta) {
    return f0 + (1.0 - f0) * pow5(1.0 - clamp(cosTheta, 0.0, 1.0));
}

// Torrance-Sparrow V-groove masking-shadowing, study (ndf):
// G = min(1, 2 (N.H)(N.V) / (V.H), 2 (N.H)(N.L) / (V.H)). VoH >= MIN_VOH (caller clamps).
float G_vGroove(float NoH, float NoV, float NoL, float VoH) {
    return min(1.0, 2.0 * NoH * min(NoV, NoL) / VoH);
}

// Kautz, Daubert, Seidel 2002, study (ndf): D(H) = scale * texel(s, t) with
// s = (H.T + 1) / 2, t = (H.B + 1) / 2. The texture is a lookup table of the upper
// hemisphere: an H below the surface (NoH <= 0) would alias an upper one, so it gets 0.
// textureLod 0: screen-space mip selection would blur the distribution, not the surface.
float D_ndfTexture(sampler2D ndf, float scale, float HoT, float HoB, float NoH) {
    if (NoH <= 0.0) return 0.0;
    vec2 st = vec2(HoT, HoB) * 0.5 + 0.5;
    return scale * textureLod(ndf, st, 0.0).r;
}

// The NDF shader's specular lobe for one light, schema (ndf):
// k_s * L_i * G * F * D(H) / (pi (N.V)). NoV >= MIN_NOV, VoH >= MIN_VOH (caller clamps).
vec3 ndfSpecular(vec3 ks, vec3 f0, vec3 Li, float D, float NoH, float NoV, float NoL, float VoH) {
    float G = G_vGroove(max(NoH, 0.0), NoV, NoL, VoH);
    return ks * Li * (G * D / (PI * NoV)) * F_schlick(f0, VoH);
}

// Paint base colour, schema (paint): LUT(s = N.L, t = N.H) for unit light, N.L falloff
// included. Both indices clamped to [0, 1], as the schema says (N.H < 0 happens where the
// viewer is below the interpolated normal's horizon).
vec3 paintBase(sampler2D lut, float NoL, float NoH) {
    return textureLod(lut, vec2(clamp(NoL, 0.0, 1.0), clamp(NoH, 0.0, 1.0)), 0.0).rgb;
}

// Blinn 1977, study (paint): specularColor * (N.H)^s. Base clamped (see MIN_POW_BASE).
vec3 blinnSpecular(vec3 color, float NoH, float exponent) {
    return color * pow(clamp(NoH, MIN_POW_BASE, 1.0), exponent);
}

// Mica flakes, schema (paint): flakeColor * (N_f.H)^e * fade(d); the caller has checked
// N.L > 0 and N_f.L > 0. Base clamped (see MIN_POW_BASE).
vec3 flakeSpecular(vec3 color, float NfoH, float exponent, float fade) {
    return color * (pow(clamp(NfoH, MIN_POW_BASE, 1.0), exponent) * fade);
}

// Flake distance attenuation, schema (paint): 1 - smoothstep(start, end, d), d in metres.
// The loader guarantees start < end (smoothstep is undefined otherwise).
float flakeFade(float d, float start, float end) {
    return 1.0 - smoothstep(start, end, d);
}

// Clear-coat reflection, study (paint): the environment along R = reflect(-V, N_c), scaled.
vec3 clearcoatReflection(samplerCube env, vec3 Nc, vec3 V, float scale) {
    return scale * texture(env, reflect(-V, Nc)).rgb;
}
