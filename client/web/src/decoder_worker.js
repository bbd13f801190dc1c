// The page's decoding worker (src/decoder.js): requests in, replies out, one at a time, in order.
import { ready } from './codec.js';
import { Decoder } from './decoder.js';

const decoder = new Decoder();
let queue = ready();
self.onmessage = (ev) => {
  queue = queue.then(() => {
    try {
      const [reply, transfer] = decoder.handle(ev.data);
      self.postMessage(reply, transfer);
    } catch (e) {
      self.postMessage({ fatal: String(e && e.stack ? e.stack : e) });
    }
  });
};
