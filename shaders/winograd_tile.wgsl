// Which tile and channel group a Winograd transform invocation handles (included via
// `//!include winograd_tile`). The including shader declares M (output tile size) and the Params
// fields c4, tiles_h, tiles_w.

struct WinogradTile {
    // channel group (4 channels)
    cg: u32,
    // tile index over all images
    tile: u32,
    img: u32,
    // the tile's first output row and column
    y0: u32,
    x0: u32,
}

// Invocation `idx` (< tiles · c4): channel groups fastest, then tiles row-major per image.
fn winograd_tile(idx: u32) -> WinogradTile {
    let tile = idx / p.c4;
    let per_img = p.tiles_h * p.tiles_w;
    let t = tile % per_img;
    return WinogradTile(idx % p.c4, tile, tile / per_img, (t / p.tiles_w) * M, (t % p.tiles_w) * M);
}
