// One episode on the dashboard, as a screenshot: opens /ui on a running `navheads serve` with
// its key, selects the episode (live or finished: the server replays its events), waits until the
// stream has ended and every step is drawn, and saves the full page.
//
// Environment: NAVHEADS_URL, NAVHEADS_KEY, NAVHEADS_EPISODE (an episode id), NAVHEADS_SHOT (the
// PNG to write), NAVHEADS_CHROMIUM (default /usr/bin/chromium). Used by scripts/vla-dashboard.sh.
import assert from "node:assert/strict";
import { mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { chromium } from "playwright-core";

const URL = process.env.NAVHEADS_URL;
const KEY = process.env.NAVHEADS_KEY;
const EPISODE = process.env.NAVHEADS_EPISODE;
const SHOT = process.env.NAVHEADS_SHOT;
const BROWSER = process.env.NAVHEADS_CHROMIUM || "/usr/bin/chromium";
assert.ok(URL && KEY && EPISODE && SHOT, "NAVHEADS_URL, NAVHEADS_KEY, NAVHEADS_EPISODE and NAVHEADS_SHOT are required");
const WAIT_MS = 60_000;

const res = await fetch(`${URL}/v1/episodes`, { headers: { Authorization: `Bearer ${KEY}` } });
assert.equal(res.status, 200, `GET /v1/episodes: ${res.status}`);
const listed = (await res.json()).episodes.find((e) => e.episode_id === EPISODE);
assert.ok(listed, `the server holds no episode ${EPISODE}`);

const profile = mkdtempSync(join(tmpdir(), "navheads-ui-"));
const context = await chromium.launchPersistentContext(profile, {
  executablePath: BROWSER,
  headless: true,
  viewport: { width: 1360, height: 1000 },
  args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync"],
});
try {
  const page = await context.newPage();
  page.on("pageerror", (err) => console.log(`page error: ${err.message}`));
  await page.goto(`${URL}/ui`);
  await page.fill("#key", KEY);
  await page.click("#key-form button");
  await page.evaluate((h) => { location.hash = h; }, `#/episodes/${EPISODE}`);
  await page.waitForSelector("#stream-state.ended", { timeout: WAIT_MS });
  const steps = listed.steps;
  await page.waitForFunction((n) => document.querySelectorAll("#rt-chart circle.pt").length >= n, steps, { timeout: WAIT_MS });
  await page.screenshot({ path: SHOT, fullPage: true });
  console.log(`${SHOT}: episode ${EPISODE}, ${steps} steps`);
} finally {
  await context.close();
  rmSync(profile, { recursive: true, force: true });
}
