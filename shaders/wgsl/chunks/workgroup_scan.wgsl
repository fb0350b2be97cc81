// Chunk: exclusive scan of one u32 per thread across a 256-thread workgroup, 3 barriers.
// Included (web/gpu/util.js, `//!include chunks/workgroup_scan.wgsl`) by scan.wgsl and
// reassemble.wgsl, which both need it; WGSL has no includes of its own.
// 16 threads scan 16 values each serially, then one thread scans the 16 partial sums
// (a Hillis-Steele scan needs 16 barriers; SwiftShader, and GPUs generally, pay per barrier).
// After the call, wg_total holds the workgroup's sum.
var<workgroup> temp: array<u32, 256>;
var<workgroup> part: array<u32, 16>;
var<workgroup> wg_total: u32;

fn wg_exclusive(t: u32, v: u32) -> u32 {
  temp[t] = v;
  workgroupBarrier();
  if (t < 16u) {
    var acc = 0u;
    for (var i = 0u; i < 16u; i++) {
      let x = temp[16u * t + i];
      temp[16u * t + i] = acc;
      acc += x;
    }
    part[t] = acc;
  }
  workgroupBarrier();
  if (t == 0u) {
    var acc = 0u;
    for (var i = 0u; i < 16u; i++) {
      let x = part[i];
      part[i] = acc;
      acc += x;
    }
    wg_total = acc;
  }
  workgroupBarrier();
  return temp[t] + part[t / 16u];
}
