#version 330 core
// Reinhard tone mapping of exposure-scaled linear radiance, then the sRGB transfer function.
uniform float u_exposure;
in vec3 v_color;
out vec4 f_color;

vec3 srgb_encode(vec3 c) {
    vec3 lo = 12.92 * c;
    vec3 hi = 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055;
    return mix(lo, hi, step(vec3(0.0031308), c));
}

void main() {
    vec3 c = max(v_color, vec3(0.0)) * u_exposure;
    c = c / (1.0 + c);
    f_color = vec4(srgb_encode(clamp(c, 0.0, 1.0)), 1.0);
}
