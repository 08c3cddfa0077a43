// The dashboard in a real browser: Debian's Chromium driven by playwright-core, against a running
// `navheads serve` (started by server/tests/ui_browser.rs, which passes its address and key).
//
// 1. A scripted episode with a forced alarm runs while /ui shows it: after each step the R_t chart
//    has one more point, the fired step gets its marker, the rollback its line; the heatmaps have
//    one row per frame and one column per instruction token, labelled with the tokens; the page
//    fits a phone-width window. Screenshots of the wide and the narrow page are saved.
// 2. With a wrong key the page shows the server's own error: status, code and message.
//
// Environment: NAVHEADS_URL, NAVHEADS_KEY, NAVHEADS_SCREENSHOTS (a folder), NAVHEADS_CHROMIUM.
import assert from "node:assert/strict";
import { mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { deflateSync } from "node:zlib";
import { chromium } from "playwright-core";

const URL = process.env.NAVHEADS_URL;
const KEY = process.env.NAVHEADS_KEY;
const SHOTS = process.env.NAVHEADS_SCREENSHOTS;
const BROWSER = process.env.NAVHEADS_CHROMIUM || "/usr/bin/chromium";
assert.ok(URL && KEY && SHOTS, "NAVHEADS_URL, NAVHEADS_KEY and NAVHEADS_SCREENSHOTS are required");
const WAIT_MS = 30_000;

// ---- frames: a PNG encoder, so the camera shows a scene and not noise -----------------------

const CRC = Array.from({ length: 256 }, (_, n) => {
  let c = n;
  for (let k = 0; k < 8; k++) c = c & 1 ? 0xedb88320 ^ (c >>> 1) : c >>> 1;
  return c >>> 0;
});
function crc32(buf) {
  let c = 0xffffffff;
  for (const b of buf) c = CRC[(c ^ b) & 0xff] ^ (c >>> 8);
  return (c ^ 0xffffffff) >>> 0;
}
function chunk(kind, data) {
  const out = Buffer.alloc(12 + data.length);
  out.writeUInt32BE(data.length, 0);
  out.write(kind, 4, "ascii");
  data.copy(out, 8);
  out.writeUInt32BE(crc32(out.subarray(4, 8 + data.length)), 8 + data.length);
  return out;
}
// A corridor seen from the robot: floor, walls and a doorway that moves with `t`.
function framePng(t) {
  const w = 160, h = 120;
  const raw = Buffer.alloc((w * 3 + 1) * h);
  for (let y = 0; y < h; y++) {
    raw[y * (w * 3 + 1)] = 0;
    for (let x = 0; x < w; x++) {
      const o = y * (w * 3 + 1) + 1 + x * 3;
      const horizon = h * 0.45;
      const door = Math.abs(x - (70 + 12 * Math.sin(t))) < 14 && y > 30 && y < horizon + 10;
      let rgb;
      if (door) rgb = [90, 60, 40];
      else if (y > horizon) {
        const d = (y - horizon) / (h - horizon);
        rgb = [120 + 80 * d, 110 + 70 * d, 95 + 50 * d];
      } else {
        const side = Math.abs(x - w / 2) / (w / 2);
        rgb = [170 + 40 * side, 175 + 35 * side, 185 + 30 * side];
      }
      raw[o] = rgb[0]; raw[o + 1] = rgb[1]; raw[o + 2] = rgb[2];
    }
  }
  const ihdr = Buffer.alloc(13);
  ihdr.writeUInt32BE(w, 0);
  ihdr.writeUInt32BE(h, 4);
  ihdr.set([8, 2, 0, 0, 0], 8);
  return Buffer.concat([
    Buffer.from([0x89, 0x50, 0x4e, 0x47, 0x0d, 0x0a, 0x1a, 0x0a]),
    chunk("IHDR", ihdr), chunk("IDAT", deflateSync(raw)), chunk("IEND", Buffer.alloc(0)),
  ]).toString("base64");
}

// ---- the API, as the robot calls it ---------------------------------------------------------

async function call(method, path, body, key = KEY) {
  const res = await fetch(URL + path, {
    method,
    headers: { Authorization: `Bearer ${key}`, "Content-Type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const text = await res.text();
  return { status: res.status, body: text ? JSON.parse(text) : null };
}

async function ok(method, path, body) {
  const r = await call(method, path, body);
  assert.ok(r.status < 300, `${method} ${path}: ${r.status} ${JSON.stringify(r.body)}`);
  return r.body;
}

// ---- the browser ----------------------------------------------------------------------------

const profile = mkdtempSync(join(tmpdir(), "navheads-ui-"));
const context = await chromium.launchPersistentContext(profile, {
  executablePath: BROWSER,
  headless: true,
  viewport: { width: 1360, height: 1000 },
  args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync"],
});
const results = { passed: 0, failed: 0 };
async function test(name, body) {
  try {
    await body();
    results.passed++;
    console.log(`ok - ${name}`);
  } catch (err) {
    results.failed++;
    console.log(`not ok - ${name}\n${err.stack || err}`);
  }
}

async function openWithKey(key) {
  const page = await context.newPage();
  page.on("pageerror", (err) => console.log(`page error: ${err.message}`));
  await page.goto(`${URL}/ui`);
  await page.fill("#key", key);
  await page.click("#key-form button");
  return page;
}

const count = (page, selector) => page.locator(selector).count();

await test("the dashboard follows a live episode: a point per step, the fired marker, the rollback, heatmaps", async () => {
  // W = 1, P = 2, τ = 0.001 above: step 0 warms up, R_t > τ from step 1, so the alarm fires at step 2.
  const created = await ok("POST", "/v1/episodes", {
    instruction: "Walk down the hallway, go through the brown door and stop.",
    detector: { heads: [[1, 0], [1, 1], [0, 2]], window: 1, patience: 2, threshold: 0.001 },
  });
  const id = created.episode_id;
  const page = await openWithKey(KEY);
  await page.evaluate((h) => { location.hash = h; }, `#/episodes/${id}`);
  await page.waitForSelector("#stream-state.live", { timeout: WAIT_MS });
  await page.waitForSelector(`#episode-rows tr[data-id="${id}"]`, { timeout: WAIT_MS });

  const poses = [[0, 0, 0], [0.75, 0, 0], [1.5, 0.1, 0.2], [0.75, 0, 0], [1.3, 0.3, 0.5], [1.8, 0.7, 0.7]];
  let last = null;
  for (let i = 0; i < poses.length; i++) {
    if (i === 3) {
      // The alarm fired at step 2: the robot drives back and rolls back to the checkpoint.
      const back = await ok("POST", `/v1/episodes/${id}/rollback`);
      assert.equal(back.checkpoint.step, 0);
      await page.waitForFunction(() => document.querySelectorAll("#rt-chart .rollback-marker").length === 1, null, { timeout: WAIT_MS });
    }
    const [x, y, yaw] = poses[i];
    last = await ok("POST", `/v1/episodes/${id}/steps`, {
      image: framePng(i), pose: { x, y, z: 0, yaw }, return_attention: true,
    });
    await page.waitForFunction((n) => document.querySelectorAll("#rt-chart circle.pt").length === n, i + 1, { timeout: WAIT_MS });
    assert.equal(await count(page, "#rt-chart circle.pt"), i + 1, `one point per step after step ${i}`);
    if (i === 2) {
      assert.ok(last.anomaly.fired, "the forced alarm fires at step 2");
      await page.waitForSelector("#rt-chart .fired-marker", { timeout: WAIT_MS });
      assert.equal(await count(page, "#rt-chart .fired-marker"), 1);
      assert.equal(await page.locator("#rt-chart circle.pt.fired").getAttribute("data-step"), "2");
    }
  }
  // After the rollback the detector fires again at the second step (the same W, P, τ).
  assert.equal(await count(page, "#rt-chart .fired-marker"), 2);
  assert.equal(await count(page, "#rt-chart .rollback-marker"), 1);
  assert.match(await page.locator("#rt-chart").textContent(), /rollback to step 0/);

  // One heatmap per detector head, frames × tokens, the tokens as column labels.
  const att = last.attention;
  const list = await ok("GET", "/v1/episodes");
  const tokens = list.episodes.find((e) => e.episode_id === id).tokens;
  assert.equal(tokens.length, att.tokens);
  await page.waitForFunction((s) => document.querySelector("#heatmaps svg.heatmap") && document.querySelector("#now-step").textContent.includes(`step ${s}`), last.step, { timeout: WAIT_MS });
  const maps = page.locator("#heatmaps svg.heatmap");
  assert.equal(await maps.count(), att.heads.length);
  for (let k = 0; k < att.heads.length; k++) {
    const map = maps.nth(k);
    assert.equal(await map.getAttribute("data-head"), `${att.heads[k][0]}:${att.heads[k][1]}`);
    assert.equal(Number(await map.getAttribute("data-rows")), att.frames);
    assert.equal(Number(await map.getAttribute("data-cols")), att.tokens);
    assert.equal(await map.locator("rect.cell").count(), att.frames * att.tokens);
    const labels = await map.locator("text.token").allTextContents();
    assert.deepEqual(labels, tokens.map((t) => (t.length > 12 ? t.slice(0, 11) + "…" : t)));
  }
  // The camera shows the frame of the latest step, the action its text.
  assert.equal(await page.locator("#camera").getAttribute("src"), `data:image/png;base64,${framePng(poses.length - 1)}`);
  assert.equal(await page.locator("#raw-text").textContent(), `“${last.action.raw_text}”`);
  // Every chart names its axes with units.
  for (const chart of ["#rt-chart", "#et-chart", "#path-chart", "#timing-chart"]) {
    const titles = await page.locator(`${chart} .axis-title`).allTextContents();
    assert.equal(titles.length, 2, chart);
    assert.ok(titles.every((t) => /\(.+\)/.test(t)), `${chart} axis titles carry units: ${titles}`);
  }
  await page.screenshot({ path: join(SHOTS, "dashboard.png"), fullPage: true });

  // A phone-width window: nothing is wider than the window.
  await page.setViewportSize({ width: 390, height: 900 });
  // Let the resize re-render (the charts redraw at the new width) before measuring.
  await page.waitForFunction(() => document.documentElement.scrollWidth <= window.innerWidth + 1, null, { timeout: 5000 }).catch(() => {});
  const overflow = await page.evaluate(() => {
    const wide = [...document.querySelectorAll("body *")]
      .filter((e) => e.getBoundingClientRect().right > window.innerWidth + 1)
      .slice(0, 5)
      .map((e) => `${e.tagName.toLowerCase()}#${e.id}.${e.className.baseVal ?? e.className}`);
    return { by: document.documentElement.scrollWidth - window.innerWidth, wide };
  });
  assert.ok(overflow.by <= 1, `the page is ${overflow.by} px wider than a 390 px window: ${overflow.wide}`);
  await page.screenshot({ path: join(SHOTS, "dashboard-narrow.png"), fullPage: true });
  await page.close();
});

await test("a wrong key shows the server's error", async () => {
  const wrong = "not-the-key";
  const expected = await call("GET", "/v1/episodes", undefined, wrong);
  assert.equal(expected.status, 401);
  const page = await openWithKey(wrong);
  await page.waitForSelector("#error:not([hidden])", { timeout: WAIT_MS });
  const shown = await page.locator("#error").textContent();
  assert.equal(shown, `401 ${expected.body.error.code}: ${expected.body.error.message}`);
  await page.screenshot({ path: join(SHOTS, "dashboard-wrong-key.png") });
  await page.close();
});

await context.close();
rmSync(profile, { recursive: true, force: true });
console.log(`${results.passed} passed, ${results.failed} failed`);
process.exit(results.failed ? 1 : 0);
