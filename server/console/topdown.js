// The live top-down view, as the paper's "navigation rendering" (reference/sean-together-format.md):
// always centred on the robot; robot, follower with a gaze ray, other pedestrians, the goal, and
// the occupancy map in black (occupied) and white (free). Map frame: metres, yaw CCW from +x.

const COLOURS = {
  outside: "#8c8c8c", // beyond the map
  unknown: "#c9c9c9", // occupancy -1
  robot: "#0a3d91",
  participant: "#0b6b2f",
  gaze: "#e07000",
  pedestrian: "#6b3fa0",
  goal: "#d0021b",
};

export class TopDownView {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.span = 14.4; // metres across the shorter side
    this.headingUp = false;
    this.map = null; // { occupancy, image (canvas) }
    this.world = {}; // kind -> latest data
    this.frames = 0; // draws with a robot pose, for tests and the status line
  }

  setMap(occupancy) {
    if (!occupancy) { this.map = null; return; }
    const { width, height, data } = occupancy;
    const image = document.createElement("canvas");
    image.width = width;
    image.height = height;
    const ctx = image.getContext("2d");
    const pixels = ctx.createImageData(width, height);
    const unknown = 0xc9;
    for (let j = 0; j < height; j++) {
      for (let i = 0; i < width; i++) {
        const v = data[j * width + i];
        // 0 free (white) .. 100 occupied (black); the row order is kept, and the draw transform
        // (y up) puts grid row 0 at the origin.
        const grey = v < 0 ? unknown : 255 - Math.round(Math.min(v, 100) * 2.55);
        const k = 4 * (j * width + i);
        pixels.data[k] = pixels.data[k + 1] = pixels.data[k + 2] = grey;
        pixels.data[k + 3] = 255;
      }
    }
    ctx.putImageData(pixels, 0, 0);
    this.map = { occupancy, image };
  }

  setWorld(byKind) { this.world = byKind; }

  resize() {
    const rect = this.canvas.getBoundingClientRect();
    const ratio = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(rect.width * ratio));
    const h = Math.max(1, Math.round(rect.height * ratio));
    if (this.canvas.width !== w || this.canvas.height !== h) {
      this.canvas.width = w;
      this.canvas.height = h;
    }
    return ratio;
  }

  draw() {
    const ratio = this.resize();
    const { ctx, canvas } = this;
    const W = canvas.width;
    const H = canvas.height;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.fillStyle = COLOURS.outside;
    ctx.fillRect(0, 0, W, H);
    const robot = this.world.robot_pose;
    if (!robot) {
      this.caption(ratio, "waiting for the robot's pose");
      return false;
    }
    const scale = Math.min(W, H) / this.span; // px per metre
    const phi = this.headingUp ? Math.PI / 2 - robot.yaw : 0;

    // World -> screen: centre on the robot, y up, optionally rotate so the robot faces up.
    const toWorld = () => {
      ctx.setTransform(1, 0, 0, 1, W / 2, H / 2);
      ctx.scale(scale, -scale);
      ctx.rotate(phi);
      ctx.translate(-robot.x, -robot.y);
    };
    toWorld();
    if (this.map) {
      const { occupancy, image } = this.map;
      ctx.save();
      ctx.translate(occupancy.origin.x, occupancy.origin.y);
      ctx.rotate(occupancy.origin.yaw || 0);
      ctx.imageSmoothingEnabled = false;
      ctx.drawImage(image, 0, 0, occupancy.width * occupancy.resolution,
        occupancy.height * occupancy.resolution);
      ctx.restore();
    }
    const px = 1 / scale; // one screen pixel in metres
    const goal = this.world.goal;
    if (goal) {
      const r = 0.35;
      ctx.strokeStyle = COLOURS.goal;
      ctx.lineWidth = 5 * ratio * px;
      ctx.beginPath();
      ctx.moveTo(goal.x - r, goal.y - r); ctx.lineTo(goal.x + r, goal.y + r);
      ctx.moveTo(goal.x - r, goal.y + r); ctx.lineTo(goal.x + r, goal.y - r);
      ctx.stroke();
    }
    for (const agent of this.world.pedestrians?.agents ?? []) {
      this.person(agent, 0.22, COLOURS.pedestrian, ratio * px);
    }
    const participant = this.world.participant_pose;
    const gaze = this.world.gaze;
    if (participant) {
      if (gaze) {
        const length = 4.0;
        ctx.strokeStyle = COLOURS.gaze;
        ctx.lineWidth = 3 * ratio * px;
        ctx.setLineDash(gaze.valid === false ? [8 * ratio * px, 6 * ratio * px] : []);
        ctx.beginPath();
        ctx.moveTo(participant.x, participant.y);
        ctx.lineTo(participant.x + length * Math.cos(gaze.yaw),
          participant.y + length * Math.sin(gaze.yaw));
        ctx.stroke();
        ctx.setLineDash([]);
      }
      this.person(participant, 0.25, COLOURS.participant, ratio * px);
    }
    // The robot: a triangle pointing along its heading.
    ctx.save();
    ctx.translate(robot.x, robot.y);
    ctx.rotate(robot.yaw);
    ctx.fillStyle = COLOURS.robot;
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = 2 * ratio * px;
    ctx.beginPath();
    ctx.moveTo(0.55, 0); ctx.lineTo(-0.35, 0.35); ctx.lineTo(-0.35, -0.35); ctx.closePath();
    ctx.fill();
    ctx.stroke();
    ctx.restore();

    this.scaleBar(ratio, scale);
    if (goal) this.goalMarker(goal, robot, phi, scale, ratio);
    if (!this.map) this.caption(ratio, "no occupancy map yet");
    this.frames += 1;
    return true;
  }

  // What the view shows, in words (the canvas's text alternative).
  describe() {
    const { robot_pose: robot, participant_pose: participant, goal, pedestrians } = this.world;
    if (!robot) return "No robot pose yet.";
    const deg = (rad) => Math.round(((rad * 180) / Math.PI + 360) % 360);
    const dist = (p) => Math.hypot(p.x - robot.x, p.y - robot.y).toFixed(1);
    const parts = [`Robot at x ${robot.x.toFixed(1)}, y ${robot.y.toFixed(1)} m, heading ${deg(robot.yaw)}°.`];
    if (participant) parts.push(`Participant ${dist(participant)} m away.`);
    const near = (pedestrians?.agents ?? []).filter((a) => dist(a) <= this.span / 2).length;
    parts.push(`${near} other pedestrian${near === 1 ? "" : "s"} in view.`);
    if (goal) parts.push(`Goal ${dist(goal)} m away.`);
    if (!this.map) parts.push("No occupancy map yet.");
    return parts.join(" ");
  }

  person(pose, radius, colour, px) {
    const { ctx } = this;
    ctx.fillStyle = colour;
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = 2 * px;
    ctx.beginPath();
    ctx.arc(pose.x, pose.y, radius, 0, 2 * Math.PI);
    ctx.fill();
    ctx.stroke();
    ctx.strokeStyle = colour;
    ctx.lineWidth = 4 * px;
    ctx.beginPath();
    ctx.moveTo(pose.x, pose.y);
    ctx.lineTo(pose.x + 1.8 * radius * Math.cos(pose.yaw), pose.y + 1.8 * radius * Math.sin(pose.yaw));
    ctx.stroke();
  }

  // A goal beyond the view: an arrow at the edge, pointing to it, with its distance.
  goalMarker(goal, robot, phi, scale, ratio) {
    const { ctx, canvas } = this;
    const dx = goal.x - robot.x;
    const dy = goal.y - robot.y;
    const ex = Math.cos(phi) * dx - Math.sin(phi) * dy;
    const ey = Math.sin(phi) * dx + Math.cos(phi) * dy;
    const cx = canvas.width / 2;
    const cy = canvas.height / 2;
    const sx = scale * ex;
    const sy = -scale * ey;
    const margin = 26 * ratio;
    const t = Math.min((cx - margin) / Math.abs(sx || 1e-9), (cy - margin) / Math.abs(sy || 1e-9));
    if (t >= 1) return; // on screen: the cross is drawn
    const x = cx + t * sx;
    const y = cy + t * sy;
    const angle = Math.atan2(sy, sx);
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.translate(x, y);
    ctx.rotate(angle);
    ctx.fillStyle = COLOURS.goal;
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = 2 * ratio;
    ctx.beginPath();
    ctx.moveTo(14 * ratio, 0); ctx.lineTo(-8 * ratio, 10 * ratio); ctx.lineTo(-8 * ratio, -10 * ratio);
    ctx.closePath();
    ctx.fill();
    ctx.stroke();
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    const label = `goal ${Math.hypot(dx, dy).toFixed(1)} m`;
    ctx.font = `bold ${14 * ratio}px system-ui, sans-serif`;
    const w = ctx.measureText(label).width;
    const lx = Math.min(Math.max(x - Math.cos(angle) * 30 * ratio - w / 2, 4 * ratio), canvas.width - w - 4 * ratio);
    const ly = Math.min(Math.max(y - Math.sin(angle) * 30 * ratio, 18 * ratio), canvas.height - 6 * ratio);
    ctx.fillStyle = "rgba(255,255,255,0.9)";
    ctx.fillRect(lx - 4 * ratio, ly - 14 * ratio, w + 8 * ratio, 19 * ratio);
    ctx.fillStyle = COLOURS.goal;
    ctx.fillText(label, lx, ly);
  }

  scaleBar(ratio, scale) {
    const { ctx, canvas } = this;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    const metres = this.span > 20 ? 5 : this.span > 10 ? 2 : 1;
    const x = 12 * ratio;
    const y = canvas.height - 14 * ratio;
    ctx.fillStyle = "rgba(255,255,255,0.85)";
    ctx.fillRect(x - 6 * ratio, y - 22 * ratio, metres * scale + 12 * ratio, 30 * ratio);
    ctx.strokeStyle = "#111";
    ctx.lineWidth = 3 * ratio;
    ctx.beginPath();
    ctx.moveTo(x, y); ctx.lineTo(x + metres * scale, y);
    ctx.stroke();
    ctx.fillStyle = "#111";
    ctx.font = `${14 * ratio}px system-ui, sans-serif`;
    ctx.fillText(`${metres} m`, x, y - 7 * ratio);
  }

  caption(ratio, text) {
    const { ctx, canvas } = this;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.font = `${16 * ratio}px system-ui, sans-serif`;
    const w = ctx.measureText(text).width;
    ctx.fillStyle = "rgba(0,0,0,0.65)";
    ctx.fillRect(canvas.width / 2 - w / 2 - 10 * ratio, 10 * ratio, w + 20 * ratio, 28 * ratio);
    ctx.fillStyle = "#fff";
    ctx.textAlign = "center";
    ctx.fillText(text, canvas.width / 2, 30 * ratio);
    ctx.textAlign = "start";
  }
}
