// When the page relights (src/relight.js): a new tick is let in only once the view pass has had
// `ratio` times the last light pass's cost; ratio 0 lets every tick in; bad settings are refused.
import { test } from 'node:test';
import assert from 'node:assert/strict';
import { RELIGHT_RATIO, RelightGate } from '../src/relight.js';

test('after a light pass the gate stays shut for ratio x its cost, then opens', () => {
  const gate = new RelightGate(2);
  assert.equal(gate.open(0), true);                    // nothing lit yet
  gate.ran(100, 400);                                  // a 300 ms light pass
  assert.equal(gate.lastCostMs, 300);
  assert.equal(gate.open(400), false);
  assert.equal(gate.open(999), false);
  assert.equal(gate.open(1000), true);                 // 400 + 2 * 300
  assert.equal(gate.passes, 1);
  assert.equal(gate.deferred, 2);
});

test('the interval floor holds where light passes are cheap', () => {
  const gate = new RelightGate(1, 250);
  gate.ran(0, 10);
  assert.equal(gate.open(200), false);
  assert.equal(gate.open(260), true);
});

test('a light pass cheaper than the frames between ticks never holds a tick back at ratio 0', () => {
  const gate = new RelightGate(0);
  for (let t = 0; t < 1000; t += 50) {
    assert.equal(gate.open(t), true);
    gate.ran(t, t + 400);                              // even a slow one
  }
  assert.equal(gate.deferred, 0);
  assert.equal(gate.passes, 20);
});

test('the default leaves the view pass at least as much time as the light pass', () => {
  assert.ok(RELIGHT_RATIO >= 1);
  const gate = new RelightGate();
  // frames of 300 ms light passes against 50 ms view-only frames: the light passes' share of the time
  let now = 0, lightMs = 0;
  while (now < 60000) {
    if (gate.open(now)) { gate.ran(now, now + 300); now += 300; lightMs += 300; } else now += 50;
  }
  assert.ok(lightMs / now <= 1 / (1 + RELIGHT_RATIO) + 0.01, `light passes took ${lightMs / now} of the time`);
  assert.ok(gate.passes > 0);
});

test('the gate says what it does', () => {
  assert.equal(new RelightGate(0).describe(), 'every tick');
  assert.equal(new RelightGate(0).everyTick, true);
  assert.equal(new RelightGate(0, 1000).everyTick, false);
  assert.equal(new RelightGate(1).describe(), 'at most 1/2 of the time');
  assert.equal(new RelightGate(0, 1000).describe(), '1000 ms apart at least');
  assert.equal(new RelightGate(3, 250).describe(), 'at most 1/4 of the time, 250 ms apart at least');
});

test('bad settings are refused with what was wrong', () => {
  assert.throws(() => new RelightGate(-1), /relight ratio must be a number >= 0, got -1/);
  assert.throws(() => new RelightGate(NaN), /relight ratio/);
  assert.throws(() => new RelightGate(1, -5), /relight interval must be a number of ms >= 0, got -5/);
});
