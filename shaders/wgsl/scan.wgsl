// Exclusive prefix sum (scan) of u32, in place, 512 elements per workgroup, multi-level.
// Mirrors nothing in Python (numpy's cumsum): it is the building block of the deterministic
// compaction (reassemble.wgsl) and of the radix sort's digit offsets (sort.wgsl).
//
// Level k: scan_blocks scans each 512-element block of `data` in place (exclusive) and
// writes the block's total to sums[block]; the caller scans `sums` the same way (next
// level, whose `data` is this level's `sums`), then add_offsets adds sums[block] back.
// No atomics, no inter-workgroup communication: portable, no forward-progress assumptions.

struct Params {
  n: u32,      // elements at this level
  _p0: u32,
  _p1: u32,
  _p2: u32,
}

@group(0) @binding(0) var<storage, read_write> data: array<u32>;
@group(0) @binding(1) var<storage, read_write> sums: array<u32>;
@group(0) @binding(2) var<uniform> params: Params;

const WG: u32 = 256u;
const PER_WG: u32 = 512u;

var<workgroup> temp: array<u32, 256>;

@compute @workgroup_size(256)
fn scan_blocks(@builtin(local_invocation_index) t: u32,
               @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
  let b = wid.x + wid.y * nwg.x;
  let n = params.n;
  let i0 = b * PER_WG + 2u * t;
  var a0 = 0u;
  var a1 = 0u;
  if (i0 < n) { a0 = data[i0]; }
  if (i0 + 1u < n) { a1 = data[i0 + 1u]; }
  let s = a0 + a1;
  temp[t] = s;
  workgroupBarrier();
  for (var off = 1u; off < WG; off = off << 1u) {
    var v = temp[t];
    if (t >= off) { v = v + temp[t - off]; }
    workgroupBarrier();
    temp[t] = v;
    workgroupBarrier();
  }
  let incl = temp[t];
  let excl = incl - s;
  if (i0 < n) { data[i0] = excl; }
  if (i0 + 1u < n) { data[i0 + 1u] = excl + a0; }
  if (t == WG - 1u && b * PER_WG < n) { sums[b] = incl; }
}

@compute @workgroup_size(256)
fn add_offsets(@builtin(local_invocation_index) t: u32,
               @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
  let b = wid.x + wid.y * nwg.x;
  let n = params.n;
  if (b * PER_WG >= n) { return; }
  let off = sums[b];
  let i0 = b * PER_WG + 2u * t;
  if (i0 < n) { data[i0] = data[i0] + off; }
  if (i0 + 1u < n) { data[i0 + 1u] = data[i0 + 1u] + off; }
}
