// Screenshot the Rerun web viewer with playwright-core + headless Chromium (software WebGL).
// Usage: node rerun_screenshot.js VIEWER_URL OUT.png [TAB_X] [TIME]
// Coordinates below assume the 1600x900 viewport and the blueprint from evaluate/replay.py.
const { chromium } = require('playwright-core');

(async () => {
  const [url, out, tabX = '209', time = '+25s'] = process.argv.slice(2);
  const browser = await chromium.launch({
    executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
    headless: true,
    args: ['--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--enable-webgl',
           '--ignore-gpu-blocklist', '--disable-background-networking', '--disable-component-update',
           '--no-first-run', '--disable-sync'],
  });
  const page = await browser.newPage({ viewport: { width: 1600, height: 900 }, deviceScaleFactor: 1 });
  page.on('pageerror', e => console.error('[pageerror]', e.message));
  const m = page.mouse, wait = ms => page.waitForTimeout(ms);
  // egui hit-tests against the previous frame, so hover first, then press/release slowly.
  const click = async (x, y) => { await m.move(x, y); await wait(400); await m.down(); await wait(150); await m.up(); await wait(600); };

  await page.goto(url);
  await wait(+(process.env.LOAD_WAIT_MS || 25000));   // wasm start + streaming the .rrd
  if (+tabX > 0) await click(+tabX, 50);               // top-level tab, e.g. "rg iter 1 (drive)"
  await m.move(380, 763); await wait(400);
  await m.dblclick(380, 763); await wait(800);         // time field in the time panel -> edit mode
  await page.keyboard.press('Control+A');
  await page.keyboard.type(time, { delay: 80 });
  await page.keyboard.press('Enter'); await wait(800);
  await page.keyboard.press('Space'); await wait(800); // pause playback
  await m.move(1595, 895);                             // park the mouse (no hover tooltips)
  await wait(4000);
  await page.screenshot({ path: out });
  await browser.close();
})();
