// Test helper: a zstd frame (RFC 8878) of one raw block, content size declared; fzstd (the
// page's decoder) only decompresses, and these tests build payloads byte by byte.
export function zstdCompress(bytes) {
  if (bytes.length >= 1 << 17) throw new Error('one raw block holds at most 128 KiB');
  const n = bytes.length;
  const head = [0x28, 0xb5, 0x2f, 0xfd, 0xa0, n & 255, (n >>> 8) & 255, (n >>> 16) & 255, n >>> 24];
  const block = (n << 3) | 1;                             // last block, raw, n bytes
  return Uint8Array.from([...head, block & 255, (block >>> 8) & 255, (block >>> 16) & 255, ...bytes]);
}
