// Exclusive prefix sum (scan) of u32, in place, SCAN_PER_WG elements per workgroup, multi-level.
// Mirrors nothing in Python (numpy's cumsum): it is the building block of the deterministic
// compaction (reassemble.wgsl) and of the radix sort's digit offsets (sort.wgsl).
//
// Level k: scan_blocks scans each SCAN_PER_WG-element block of `data` in place (exclusive) and
// writes the block's total to sums[block]; the caller scans `sums` the same way (next
// level, whose `data` is this level's `sums`), then add_offsets adds sums[block] back.
// No atomics, no inter-workgroup communication: portable, no forward-progress assumptions.

struct Params {
  n: u32,      // elements at this level
}

@group(0) @binding(0) var<storage, read_write> data: array<u32>;
@group(0) @binding(1) var<storage, read_write> sums: array<u32>;
@group(0) @binding(2) var<uniform> params: Params;

//!constants

//!include chunks/workgroup_scan.wgsl

@compute @workgroup_size(WG)
fn scan_blocks(@builtin(local_invocation_index) t: u32,
               @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
  let b = wid.x + wid.y * nwg.x;
  let n = params.n;
  let i0 = b * SCAN_PER_WG + SCAN_PER_THREAD * t;
  var a: array<u32, SCAN_PER_THREAD>;
  var s = 0u;
  for (var k = 0u; k < SCAN_PER_THREAD; k++) {
    if (i0 + k < n) { a[k] = data[i0 + k]; }
    s += a[k];
  }
  var excl = wg_exclusive(t, s);
  for (var k = 0u; k < SCAN_PER_THREAD; k++) {
    if (i0 + k < n) { data[i0 + k] = excl; }
    excl += a[k];
  }
  if (t == 0u && b * SCAN_PER_WG < n) { sums[b] = wg_total; }
}

@compute @workgroup_size(WG)
fn add_offsets(@builtin(local_invocation_index) t: u32,
               @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
  let b = wid.x + wid.y * nwg.x;
  let n = params.n;
  if (b * SCAN_PER_WG >= n) { return; }
  let off = sums[b];
  let i0 = b * SCAN_PER_WG + SCAN_PER_THREAD * t;
  for (var k = 0u; k < SCAN_PER_THREAD; k++) {
    if (i0 + k < n) { data[i0 + k] = data[i0 + k] + off; }
  }
}
