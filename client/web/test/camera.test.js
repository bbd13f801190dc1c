// Named cameras in the page (#camera=ground|flight): the same eye, target and field of view as the desktop viewer's
// (client/camera.py CAMERA_PRESETS, copied by python -m flatcloud.copies), and orbits as before.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { CAMERA_PRESETS, parseCamera } from '../src/camera.js';

test('a preset is its table row scaled to the grid', () => {
  const n = [256, 256, 32];
  for (const [name, [eye, target, fov]] of Object.entries(CAMERA_PRESETS)) {
    const cam = parseCamera(name, n);
    assert.deepEqual(cam.eye, eye.map((f, i) => f * n[i]), name);
    assert.deepEqual(cam.target, target.map((f, i) => f * n[i]), name);
    assert.equal(cam.fovY, fov);
  }
  assert.ok(parseCamera('ground', n).forward[1] > 0.9);
  assert.ok(parseCamera('flight', n).forward[2] < 0);
});

test('orbits parse as before and anything else is refused', () => {
  const cam = parseCamera('orbit:90,0,1', [10, 10, 10]);
  assert.ok(Math.abs(cam.eye[0] - 5) < 1e-9 && cam.eye[1] > 5);
  assert.equal(parseCamera('sideways', [10, 10, 10]), null);
  assert.equal(parseCamera('toString', [10, 10, 10]), null);       // not an inherited property either
});
