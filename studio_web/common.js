// Small helpers shared by the pages: JSON fetch with errors shown, and the page header.
async function api(path, options = {}) {
  const response = await fetch(path, {headers: {"content-type": "application/json"}, ...options});
  const text = await response.text();
  const body = text ? JSON.parse(text) : null;
  if (!response.ok) throw new Error((body && body.detail && JSON.stringify(body.detail)) || response.statusText);
  return body;
}

function header(here) {
  const links = [["index.html", "Studio"], ["drive.html", "Drive"], ["learn.html", "Learn a clip"], ["jobs.html", "Jobs"], ["eval.html", "Evaluation"],
                 ["/docs", "API docs"]];
  const nav = links.map(([href, label]) =>
    `<a href="${href}" class="${href === here ? "here" : ""}">${label}</a>`).join("");
  document.body.insertAdjacentHTML("afterbegin", `<header><h1>BFM Studio</h1>${nav}</header>`);
}

function escapeHtml(s) {
  return String(s).replace(/[&<>"]/g, c => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;"}[c]));
}

// A line chart of one or more series on a canvas (no library).
function drawCurve(canvas, points, keys) {
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (!points.length) { ctx.fillText("no curve yet", 10, 20); return; }
  const colors = ["#e4572e", "#2e86ab", "#76b041", "#8e44ad"];
  const xs = points.map(p => p.step ?? 0);
  const [x0, x1] = [Math.min(...xs), Math.max(...xs) || 1];
  const pad = 30;
  keys.forEach((key, k) => {
    const ys = points.map(p => p[key]).filter(v => Number.isFinite(v));
    if (!ys.length) return;
    const [y0, y1] = [Math.min(...ys), Math.max(...ys)];
    ctx.strokeStyle = colors[k % colors.length];
    ctx.beginPath();
    points.forEach((p, i) => {
      if (!Number.isFinite(p[key])) return;
      const x = pad + (canvas.width - 2 * pad) * ((p.step - x0) / ((x1 - x0) || 1));
      const y = canvas.height - pad - (canvas.height - 2 * pad) * ((p[key] - y0) / ((y1 - y0) || 1));
      i ? ctx.lineTo(x, y) : ctx.moveTo(x, y);
    });
    ctx.stroke();
    ctx.fillStyle = ctx.strokeStyle;
    ctx.fillText(`${key}: ${y0.toPrecision(3)} .. ${y1.toPrecision(3)}`, pad, 14 + 12 * k);
  });
  ctx.fillStyle = "#555";
  ctx.fillText(`step ${x0} .. ${x1}`, canvas.width - 120, canvas.height - 8);
}
