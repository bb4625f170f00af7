#version 330 core
// Writes (triangle index + 1) as a 24-bit integer in RGB; 0 stays background.
// Drawn under pyrender's SEG flag, which disables MSAA, so every pixel holds one exact id.
// `color` is pyrender's per-node SEG uniform; we pass 1.0 and use it as an enable factor.
uniform vec3 color;
out vec4 frag_color;

void main()
{
    int id = (gl_PrimitiveID + 1) * int(color.r + 0.5);
    frag_color = vec4(float(id & 255) / 255.0,
                      float((id >> 8) & 255) / 255.0,
                      float((id >> 16) & 255) / 255.0,
                      1.0);
}
