// Test helper: a zstd frame (RFC 8878) of raw blocks (at most 128 KiB each), content size declared; fzstd
// (the page's decoder) only decompresses, and these tests build payloads byte by byte.  `window`: declare a
// window descriptor (not single-segment) of that exponent instead (window 2^(10 + window) bytes); `block`: bytes
// per raw block (small blocks split numbers across the decoder's pieces).
export function zstdCompress(bytes, window = null, block = 1 << 17) {
  const n = bytes.length;
  const head = window === null
    ? [0x28, 0xb5, 0x2f, 0xfd, 0xa0, n & 255, (n >>> 8) & 255, (n >>> 16) & 255, n >>> 24]
    : [0x28, 0xb5, 0x2f, 0xfd, 0x80, window << 3, n & 255, (n >>> 8) & 255, (n >>> 16) & 255, n >>> 24];
  const out = [...head];
  const BLOCK = block;
  for (let p = 0; p < n || p === 0; p += BLOCK) {
    const m = Math.min(BLOCK, n - p), last = p + BLOCK >= n ? 1 : 0;
    const block = (m << 3) | last;                        // raw, m bytes
    out.push(block & 255, (block >>> 8) & 255, (block >>> 16) & 255);
    for (let i = 0; i < m; i++) out.push(bytes[p + i]);
    if (n === 0) break;
  }
  return Uint8Array.from(out);
}
