// Spark (npm @sparkjsdev/spark, on three.js, WebGL2) drawing the same exported frame as the
// PlayCanvas peer (benchmarks/bench_browser_page.js), from the same camera at the same canvas
// size. Loaded into benchmarks/bench_browser_spark.html (its import map resolves "three").
//
// Spark sorts in a web worker, asynchronously, and draws with whatever order it has; a frame
// here = renderer.render(scene, camera) (Spark's per-frame GPU work: its splat update and
// the draw) for nFrames frames, then a one-pixel readPixels (the GPU is done), with the camera turning by 0.05 degrees
// between frames as for PlayCanvas; before timing, we wait until a sort for the pose is done.
import * as THREE from "three";
import { SparkRenderer, SplatMesh } from "@sparkjsdev/spark";
import { cameraFromJSON, resized } from "../web/camera.js";
import { glPose, quatFromMatrix } from "./bench_browser_page.js";

export async function benchSpark({ ply, sizes = [[1024, 1024]], nFrames = 3, camera, jitterDeg = 0.05, capture = false }) {
  const t0 = performance.now();
  const [w0, h0] = sizes[0];
  const canvas = document.createElement("canvas");
  canvas.width = w0; canvas.height = h0;
  document.body.appendChild(canvas);
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: false, alpha: false, preserveDrawingBuffer: true });
  const gl = renderer.getContext();
  if (!(gl instanceof WebGL2RenderingContext)) throw new Error("Spark needs WebGL2; this browser gave none");
  renderer.setPixelRatio(1);
  renderer.setClearColor(0x000000, 1);
  const scene = new THREE.Scene();
  const spark = new SparkRenderer({ renderer });
  scene.add(spark);
  const mesh = new SplatMesh({ url: ply });
  await mesh.initialized;
  scene.add(mesh);
  const cj = cameraFromJSON(camera);
  const cam3 = new THREE.PerspectiveCamera((cj.fov[1] * 180) / Math.PI, w0 / h0, 0.01, 1000);
  const setPose = (c) => {
    const { position, matrix3 } = glPose(c);
    const [w, x, y, z] = quatFromMatrix(matrix3);
    cam3.position.set(position[0], position[1], position[2]);
    cam3.quaternion.set(x, y, z, w);
    cam3.updateMatrixWorld(true);
  };
  // gl.finish() does not wait for the GPU process in Chromium; reading a pixel does
  const pixel = new Uint8Array(4);
  const finish = () => { gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, pixel); };
  const info = gl.getExtension("WEBGL_debug_renderer_info");
  const out = { version: null, sizes: [], glRenderer: info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER) };
  for (const [w, h] of sizes) {
    canvas.width = w; canvas.height = h;
    renderer.setSize(w, h, false);
    cam3.aspect = w / h;
    cam3.updateProjectionMatrix();
    const c = resized(cj, w, h);
    // warm-up until the worker's sort for this pose has come back (a few frames, some waits)
    for (let i = 0; i < 8; i++) {
      setPose(c);
      renderer.render(scene, cam3);
      finish();
      await new Promise((r) => setTimeout(r, i < 4 ? 50 : 300));
    }
    const tStart = performance.now();
    for (let i = 0; i < nFrames; i++) {
      const a = ((i % 2 ? 1 : -1) * jitterDeg * Math.PI) / 180;
      const co = Math.cos(a), si = Math.sin(a);
      setPose({ ...c, center: [c.center[0] * co + c.center[2] * si, c.center[1], -c.center[0] * si + c.center[2] * co] });
      renderer.render(scene, cam3);
    }
    finish();
    out.sizes.push({ width: w, height: h, frame: (performance.now() - tStart) / nFrames });
  }
  if (capture) {
    const [w, h] = sizes[0];
    canvas.width = w; canvas.height = h;
    renderer.setSize(w, h, false);
    cam3.aspect = w / h;
    cam3.updateProjectionMatrix();
    setPose(resized(cj, w, h));
    for (let i = 0; i < 4; i++) { renderer.render(scene, cam3); finish(); await new Promise((r) => setTimeout(r, 300)); }
    renderer.render(scene, cam3);
    const px = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
    const flipped = new Uint8Array(w * h * 4); // GL rows are bottom-up
    for (let y = 0; y < h; y++) flipped.set(px.subarray((h - 1 - y) * w * 4, (h - y) * w * 4), y * w * 4);
    let bin = "";
    for (let i = 0; i < flipped.length; i += 0x8000) bin += String.fromCharCode.apply(null, flipped.subarray(i, i + 0x8000));
    out.capture = { width: w, height: h, rgba: btoa(bin) };
  }
  out.wallS = (performance.now() - t0) / 1000;
  mesh.dispose?.();
  renderer.dispose();
  canvas.remove();
  return out;
}
