// Header (// @include table.glsl): where item i of a table (gpu/buffers.py) starts: an RGBA32UI texture of
// items of K texels each, W texels a row (W a multiple of K, so an item never straddles two rows). Texel j
// of the item is texelFetch(table, table_at(W, K, i) + ivec2(j, 0), 0).
ivec2 table_at(uint W, uint K, uint i) {
    uint x = i * K;
    return ivec2(int(x % W), int(x / W));
}
