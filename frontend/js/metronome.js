// The subject's metronome: Web Audio clicks at the period 1/ER_T, and a visual beat.
//
// The standard look-ahead scheduler: a 25-ms timer schedules every click that falls in the
// next 100 ms on the audio clock (AudioContext.currentTime), so a busy main thread delays
// the timer, never the clicks. A period change keeps the phase: the next click is the last
// scheduled one plus the new period, so the beat never jumps or doubles.
//
// Browsers start audio only after a gesture: `enableSound()` must be called from a tap.
// Until then the scheduler runs on the page clock (performance.now) and only the visual
// beat shows, so a muted tablet still paces the subject.
//
// For tests, `window.cardiopaceMetronome` mirrors the state: `running`, `period` (s),
// `scheduled` (the last 20 click times, s, on the clock in use; cleared when the metronome
// (re)starts, changes clock or skips the clicks a stall missed, so consecutive entries are
// always one period apart), and
// `sound` (audio enabled) and `clock()` (the current time on that clock, s).

// how long a tap waits for the audio output to start (resume()) before giving up, ms
const RESUME_TIMEOUT_MS = 3000;
const LOOK_AHEAD_S = 0.1;
const TIMER_MS = 25;
const KEEP = 20;
// a restart's first click waits this long, so it is never scheduled in the past
const START_DELAY_S = 0.05;
const CLICK_HZ = 1500;
const CLICK_S = 0.03;
const FLASH_MS = 120;

function audioContextClass() {
  return window.AudioContext || window.webkitAudioContext || null;
}

export class Metronome {
  /**
   * @param {object} [options]
   * @param {(atMs: number) => void} [options.onBeat] called at each click (page clock, ms)
   * @param {(on: boolean) => void} [options.onFlash] called with true at a click, false after
   * @param {() => void} [options.onSound] called when the sound goes on or off
   */
  constructor({ onBeat = null, onFlash = null, onSound = null } = {}) {
    this.onBeat = onBeat;
    this.onFlash = onFlash;
    this.onSound = onSound;
    this.ctx = null;
    this.gain = null;
    // which clock the clicks are on: the audio clock once it runs, else the page's
    this.onAudio = false;
    this.muted = false;
    this.running = false;
    this.period = null;
    this.next = null;
    this.last = null;
    this.scheduled = [];
    this.timer = null;
    this.flashTimers = new Set();
    this.expose();
  }

  /** Whether audio is on (a gesture started it and it is not muted). */
  get sound() {
    return this.onAudio && !this.muted;
  }

  /** Seconds on the clock the clicks are scheduled on. */
  now() {
    return this.onAudio ? this.ctx.currentTime : performance.now() / 1000;
  }

  /** Move the beat to the audio clock while it runs, back to the page's when it stops. */
  followAudio() {
    const onAudio = this.ctx !== null && this.ctx.state === "running";
    if (onAudio === this.onAudio) {
      return;
    }
    this.onAudio = onAudio;
    if (this.running) {
      this.restart();
    }
    this.expose();
    if (this.onSound !== null) {
      this.onSound();
    }
  }

  /**
   * Start the audio; call it from a user gesture (a tap, a key press).
   * @returns {Promise<boolean>} whether the audio clock runs
   */
  async enableSound() {
    const Ctx = audioContextClass();
    if (Ctx === null) {
      return false;
    }
    if (this.ctx === null) {
      this.ctx = new Ctx({ latencyHint: "interactive" });
      this.gain = this.ctx.createGain();
      this.gain.gain.value = 1;
      this.gain.connect(this.ctx.destination);
      // a phone call or the OS may suspend the audio: the beat goes on on the page clock
      this.ctx.addEventListener("statechange", () => this.followAudio());
    }
    this.mute(false);
    if (this.ctx.state !== "running") {
      // without an audio output (no sound card, none selected) resume() may never settle:
      // give up after a while and let the beat go on, silent, on the page clock
      let timer = null;
      const late = new Promise((resolve) => {
        timer = setTimeout(resolve, RESUME_TIMEOUT_MS);
      });
      try {
        await Promise.race([this.ctx.resume(), late]);
      } finally {
        clearTimeout(timer);
      }
    }
    this.followAudio();
    return this.onAudio;
  }

  /** Silence the clicks but keep the beat (and the audio clock). */
  mute(muted = true) {
    this.muted = muted;
    if (this.gain !== null) {
      this.gain.gain.value = muted ? 0 : 1;
    }
    this.expose();
    if (this.onSound !== null) {
      this.onSound();
    }
  }

  /**
   * Click every `periodS` seconds; null or a non-positive period stops the clicks.
   * @param {number | null} periodS
   */
  setPeriod(periodS) {
    if (periodS === null || periodS === undefined || !Number.isFinite(periodS) || periodS <= 0) {
      this.stop();
      return;
    }
    const changed = this.period !== periodS;
    this.period = periodS;
    if (!this.running) {
      this.running = true;
      this.restart();
    } else if (changed && this.last !== null) {
      // keep the phase: the next click is one new period after the last one
      this.next = Math.max(this.last + periodS, this.now() + 0.005);
    }
    if (this.timer === null) {
      this.timer = setInterval(() => this.schedule(), TIMER_MS);
    }
    this.schedule();
    this.expose();
  }

  /** Stop clicking (STOP, a stale cue, the end); clicks already scheduled are cancelled. */
  stop() {
    this.running = false;
    this.period = null;
    this.next = null;
    this.last = null;
    if (this.timer !== null) {
      clearInterval(this.timer);
      this.timer = null;
    }
    for (const id of this.flashTimers) {
      clearTimeout(id);
    }
    this.flashTimers.clear();
    if (this.onFlash !== null) {
      this.onFlash(false);
    }
    // clicks already handed to the audio graph would still sound: cut the output at once
    if (this.gain !== null && this.ctx !== null) {
      const g = this.gain;
      this.gain = this.ctx.createGain();
      this.gain.gain.value = this.muted ? 0 : 1;
      this.gain.connect(this.ctx.destination);
      g.disconnect();
    }
    this.expose();
  }

  restart() {
    this.scheduled = [];
    this.last = null;
    this.next = this.now() + START_DELAY_S;
  }

  /** After a stall: the next click is the first on the old phase that is still ahead. */
  skipMissed(now) {
    const missed = Math.ceil((now + START_DELAY_S - this.next) / this.period);
    this.next += missed * this.period;
    // the gap is not one period: start the record again, so that its consecutive entries
    // stay one period apart
    this.scheduled = [];
  }

  schedule() {
    if (!this.running || this.period === null || this.next === null) {
      return;
    }
    const now = this.now();
    if (this.next < now - 2 * LOOK_AHEAD_S) {
      // the page stalled or slept (a busy tablet, a hidden tab): skip the missed clicks
      // rather than play them late in a burst, and keep the beat's phase, so the subject
      // who kept pedalling through the gap is still on the beat when it comes back
      this.skipMissed(now);
    }
    const horizon = now + LOOK_AHEAD_S;
    let added = false;
    while (this.next < horizon) {
      this.click(this.next);
      this.last = this.next;
      this.scheduled.push(this.next);
      if (this.scheduled.length > KEEP) {
        this.scheduled.shift();
      }
      this.next += this.period;
      added = true;
    }
    if (added) {
      this.expose();
    }
  }

  click(at) {
    if (this.sound && this.gain !== null) {
      const ctx = this.ctx;
      const osc = ctx.createOscillator();
      const env = ctx.createGain();
      osc.frequency.value = CLICK_HZ;
      env.gain.setValueAtTime(0.0001, at);
      env.gain.exponentialRampToValueAtTime(0.9, at + 0.002);
      env.gain.exponentialRampToValueAtTime(0.0001, at + CLICK_S);
      osc.connect(env);
      env.connect(this.gain);
      osc.start(at);
      osc.stop(at + CLICK_S + 0.01);
    }
    // the visual beat at the click's time, converted from the scheduling clock
    const delayMs = Math.max(0, (at - this.now()) * 1000);
    const on = setTimeout(() => {
      this.flashTimers.delete(on);
      if (this.onFlash !== null) {
        this.onFlash(true);
      }
      if (this.onBeat !== null) {
        this.onBeat(performance.now());
      }
      const off = setTimeout(() => {
        this.flashTimers.delete(off);
        if (this.onFlash !== null) {
          this.onFlash(false);
        }
      }, FLASH_MS);
      this.flashTimers.add(off);
    }, delayMs);
    this.flashTimers.add(on);
  }

  expose() {
    window.cardiopaceMetronome = {
      running: this.running,
      period: this.period,
      scheduled: this.scheduled.slice(),
      sound: this.sound,
      clock: () => this.now(),
    };
  }
}
