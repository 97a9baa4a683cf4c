// Display decimation of long series: min-max per bucket, so peaks and saturation stay visible
// while a 20 000-sample run draws about `points` points per trace. The full data stays in
// memory (and on download); only what plotly gets is decimated.

// indices to keep of a series y (length n) for about `points` points: the first and last
// sample and, per bucket, the positions of its minimum and maximum in time order.
// Non-finite values (gaps) are kept so a gap stays a gap.
export function minMaxIndices(y, points) {
  const n = y.length;
  if (n <= points) return null;
  const buckets = Math.max(1, Math.floor(points / 2));
  const size = n / buckets;
  const keep = [0];
  for (let b = 0; b < buckets; b++) {
    const lo = Math.floor(b * size);
    const hi = Math.min(n, Math.floor((b + 1) * size));
    let imin = -1, imax = -1, gap = -1;
    for (let i = lo; i < hi; i++) {
      const v = y[i];
      if (v === null || !Number.isFinite(v)) { if (gap < 0) gap = i; continue; }
      if (imin < 0 || v < y[imin]) imin = i;
      if (imax < 0 || v > y[imax]) imax = i;
    }
    const picks = [imin, imax, gap].filter((i) => i >= 0).sort((a, b2) => a - b2);
    for (const i of picks) if (i !== keep[keep.length - 1]) keep.push(i);
  }
  if (keep[keep.length - 1] !== n - 1) keep.push(n - 1);
  return keep;
}

// a decimated (x, y) pair; unchanged when short
export function decimate(x, y, points) {
  const idx = minMaxIndices(y, points);
  if (!idx) return { x, y, decimated: false };
  return { x: idx.map((i) => x[i]), y: idx.map((i) => y[i]), decimated: true };
}
