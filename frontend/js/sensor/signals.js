// The phone page's two signals, as pure code: the accelerometer's resampling onto the
// 50-Hz grid (linear interpolation between events, t = k × 20 ms; a gap of more than
// 0.5 s restarts the grid), and the Bluetooth Heart Rate Measurement (0x2A37) parser.

const FS_HZ = 50;
const DT_MS = 1000 / FS_HZ;
const MAX_GAP_S = 0.5;

// -- accelerometer: resampling onto the 50-Hz grid ----------------------------------------

export class Resampler {
  constructor(emit) {
    this.emit = emit;
    this.prev = null;
    this.k = null;
  }

  reset() {
    this.prev = null;
    this.k = null;
  }

  /** One event at t seconds with acceleration (x, y, z), m/s². */
  push(t, x, y, z) {
    const cur = { t, v: [x, y, z] };
    const prev = this.prev;
    if (prev !== null && t <= prev.t) {
      return; // a repeated or late event
    }
    if (prev === null || t - prev.t > MAX_GAP_S) {
      this.prev = cur;
      this.k = Math.ceil((t * 1000) / DT_MS - 1e-9);
      if (Math.abs(this.gridT(this.k) - t) < 1e-9) {
        this.emit(this.gridT(this.k), cur.v);
        this.k += 1;
      }
      return;
    }
    while (this.gridT(this.k) <= t + 1e-9) {
      const g = this.gridT(this.k);
      const f = (g - prev.t) / (t - prev.t);
      this.emit(g, [0, 1, 2].map((i) => prev.v[i] + f * (cur.v[i] - prev.v[i])));
      this.k += 1;
    }
    this.prev = cur;
  }

  gridT(k) {
    return (k * DT_MS) / 1000;
  }
}

// -- heart-rate belt (Bluetooth Heart Rate Measurement, 0x2A37) -----------------------------

/**
 * Parse a Heart Rate Measurement value.
 * @param {DataView} dv
 * @returns {{bpm: number, contact: boolean | null, energyKj: number | null, rr: number[]}}
 *   rr in seconds (the characteristic carries 1/1024 s)
 */
export function parseHeartRate(dv) {
  if (!(dv instanceof DataView) || dv.byteLength < 2) {
    throw new RangeError("a Heart Rate Measurement has at least 2 bytes");
  }
  const flags = dv.getUint8(0);
  const hr16 = (flags & 0x01) !== 0;
  const contactSupported = (flags & 0x04) !== 0;
  const contact = contactSupported ? (flags & 0x02) !== 0 : null;
  const hasEnergy = (flags & 0x08) !== 0;
  const hasRr = (flags & 0x10) !== 0;
  let offset = 1;
  if (hr16 && dv.byteLength < 3) {
    throw new RangeError("a 16-bit heart rate needs 3 bytes");
  }
  const bpm = hr16 ? dv.getUint16(offset, true) : dv.getUint8(offset);
  offset += hr16 ? 2 : 1;
  let energyKj = null;
  if (hasEnergy && offset + 2 <= dv.byteLength) {
    energyKj = dv.getUint16(offset, true);
    offset += 2;
  }
  const rr = [];
  if (hasRr) {
    for (; offset + 2 <= dv.byteLength; offset += 2) {
      rr.push(dv.getUint16(offset, true) / 1024);
    }
  }
  return { bpm, contact, energyKj, rr };
}
