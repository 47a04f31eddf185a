#version 430
flat in int v_index;
layout(location = 0) out int index;
void main() { index = v_index; }
