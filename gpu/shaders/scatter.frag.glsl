#version 330 core
flat in vec4 v_flux[GROUPS];
layout(location = 0) out vec4 flux[GROUPS];
void main() {
    for (int g = 0; g < GROUPS; ++g) flux[g] = v_flux[g];
}
