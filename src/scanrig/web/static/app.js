// scanrig serve: upload a scan, watch it rig, inspect and correct the skeleton,
// play a bundled motion, download the files. Talks to the routes of serve.py.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const $ = (id) => document.getElementById(id);
const canvas = $('canvas');
// preserveDrawingBuffer: the browser test reads the canvas back
const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
const scene = new THREE.Scene();
scene.background = new THREE.Color(0xf2f2ee);
const camera = new THREE.PerspectiveCamera(40, 1, 0.01, 100);
camera.position.set(0, 1.1, 3.6);
const controls = new OrbitControls(camera, canvas);
controls.target.set(0, 0.9, 0);
scene.add(new THREE.HemisphereLight(0xffffff, 0x667788, 2.5));
const sun = new THREE.DirectionalLight(0xffffff, 1.5);
sun.position.set(1, 3, 2);
scene.add(sun);
scene.add(new THREE.GridHelper(4, 8, 0xbbbbbb, 0xdddddd));

const loader = new GLTFLoader();
const timer = new THREE.Timer();
const raycaster = new THREE.Raycaster();
let job = null;          // the job's status from the server
let model = null;        // the loaded glTF scene
let helper = null;       // its SkeletonHelper
let mixer = null;        // playing an animation when set
let markers = [];        // one sphere per joint, following its bone
let dragging = null;     // {marker, plane} while a joint is dragged

function say(text, kind = 'info') {
  $('message').textContent = text;
  $('message').className = kind;
}

function progress(fraction, label) {
  $('progress').hidden = false;
  $('bar').style.width = `${Math.round(100 * Math.max(0, Math.min(1, fraction)))}%`;
  $('stage').textContent = label;
}

function resize() {
  const { clientWidth: w, clientHeight: h } = canvas;
  if (canvas.width !== w || canvas.height !== h) {
    renderer.setSize(w, h, false);
    camera.aspect = w / Math.max(h, 1);
    camera.updateProjectionMatrix();
  }
}

// while a motion plays, the camera travels with the hips (root motion would carry the
// body out of view), keeping the user's angle and distance
const followed = { last: null };
function follow() {
  const hips = model && model.getObjectByName('hips');
  if (!hips) return;
  const now = hips.getWorldPosition(new THREE.Vector3());
  if (followed.last) {
    const step = now.clone().sub(followed.last).setY(0);
    camera.position.add(step);
    controls.target.add(step);
  }
  followed.last = now;
}

function frame(time) {
  requestAnimationFrame(frame);
  resize();
  timer.update(time);
  if (mixer) {
    mixer.update(timer.getDelta());
    follow();
  }
  for (const m of markers) if (!dragging || dragging.marker !== m) m.userData.bone.getWorldPosition(m.position);
  controls.update();
  renderer.render(scene, camera);
}
frame();

// ------------------------------------------------------------------ upload and progress

function upload(file) {
  clear();
  say(`Uploading ${file.name}…`);
  document.body.dataset.state = 'uploading';
  const xhr = new XMLHttpRequest();  // not fetch: XHR reports upload progress
  xhr.open('POST', `/api/jobs?name=${encodeURIComponent(file.name)}&skeleton=${encodeURIComponent($('skeleton').value || 'scanrig')}`);
  xhr.setRequestHeader('Content-Type', 'application/octet-stream');
  xhr.upload.onprogress = (e) => {
    if (e.lengthComputable) progress(0.1 * e.loaded / e.total, `uploading ${Math.round(100 * e.loaded / e.total)} %`);
  };
  xhr.onload = () => {
    let body = {};
    try { body = JSON.parse(xhr.responseText); } catch (e) { /* not JSON */ }
    if (xhr.status >= 400) return fail(body.error || `the upload was refused (HTTP ${xhr.status})`);
    job = body;
    remember(job);
    history.replaceState(null, '', `#job=${job.id}`);  // the permalink: reload or share it
    say(`Rigging ${job.name}…`);
    poll();
  };
  xhr.onerror = () => fail('the upload failed: the connection was lost (or the file is over the size limit)');
  xhr.send(file);
}

function fail(text) {
  say(text, 'error');
  $('progress').hidden = true;
  $('delete').hidden = !(job && job.id);  // a failed job can be deleted too
  document.body.dataset.state = 'failed';
}

async function poll(delay = 250) {
  const id = job && job.id;
  let response, status;
  try {
    response = await fetch(`/api/jobs/${id}`);
    status = await response.json();
  } catch (e) {  // the server restarts or the network dropped: keep trying, the job goes on
    if (!job || job.id !== id) return;
    say(`Connection to the server lost; retrying… (${job.name || 'the job'} is kept on the server)`, 'error');
    return setTimeout(() => poll(Math.min(2 * delay, 4000)), delay);
  }
  if (!job || job.id !== id) return;  // another job was opened meanwhile
  if (!response.ok) return fail(status.error);
  if (status.state === 'queued') {
    say(`Rigging ${status.name}…`);
    progress(0.1, status.position ? `queued: ${status.position} ahead` : 'queued');
  } else if (status.state === 'running') {
    say(`Rigging ${status.name}…`);
    progress(0.1 + 0.9 * status.progress, `${status.stage}…`);
  }
  if (status.state === 'done') {
    job = status;
    await showRig();
  } else if (status.state === 'failed') {
    job = status;
    fail(status.error);
  } else {
    setTimeout(poll, 250);
  }
}

// ------------------------------------------------------------------ this browser's jobs and permalinks

const HISTORY = 'scanrig.jobs';

function remembered() {
  try { return JSON.parse(localStorage.getItem(HISTORY)) || []; } catch (e) { return []; }
}

function remember(status) {
  const jobs = remembered().filter((j) => j.id !== status.id);
  jobs.unshift({ id: status.id, name: status.name, created: status.created || Date.now() / 1000 });
  localStorage.setItem(HISTORY, JSON.stringify(jobs.slice(0, 50)));
  listJobs();
}

function forget(id) {
  localStorage.setItem(HISTORY, JSON.stringify(remembered().filter((j) => j.id !== id)));
  listJobs();
}

function listJobs() {
  const list = $('history');
  list.innerHTML = '';
  for (const { id, name } of remembered()) {
    const item = document.createElement('li');
    const link = document.createElement('a');
    link.href = `#job=${id}`;
    link.textContent = name || id.slice(0, 8);
    item.appendChild(link);
    list.appendChild(item);
  }
  $('jobs').hidden = !list.children.length;
}

function openJob(id) {  // a job from its permalink: where it is now, whatever happened meanwhile
  if (job && job.id === id) return;
  clear();
  job = { id };
  say('Opening the job…');
  poll();
}

window.addEventListener('hashchange', () => {
  const id = new URLSearchParams(location.hash.slice(1)).get('job');
  if (id) openJob(id);
});

// ------------------------------------------------------------------ the rig in the viewer

function clear() {
  if (model) scene.remove(model);
  if (helper) scene.remove(helper);
  for (const m of markers) scene.remove(m);
  model = helper = mixer = null;
  markers = [];
  $('result').hidden = true;
  $('delete').hidden = true;
  $('joints').innerHTML = '';
}

async function load(url) {
  const gltf = await loader.loadAsync(url);
  if (model) scene.remove(model);
  if (helper) scene.remove(helper);
  for (const m of markers) scene.remove(m);
  model = gltf.scene;
  // scans have holes: show the inside of the surface too
  model.traverse((o) => { if (o.isMesh) o.material.side = THREE.DoubleSide; });
  scene.add(model);
  helper = new THREE.SkeletonHelper(model);
  helper.material.linewidth = 2;
  helper.material.depthTest = false;
  scene.add(helper);
  markers = Object.keys(job.joints).map((name) => {
    const low = job.low_confidence.includes(name);
    const marker = new THREE.Mesh(new THREE.SphereGeometry(0.018, 12, 8),
      new THREE.MeshBasicMaterial({ color: low ? 0xdd7700 : 0xcc2244, depthTest: false }));
    marker.renderOrder = 2;
    marker.userData = { name, bone: model.getObjectByName(name) };
    scene.add(marker);
    return marker;
  });
  return gltf;
}

function frameCamera() {
  const box = new THREE.Box3().setFromObject(model);
  const size = box.getSize(new THREE.Vector3());
  const centre = box.getCenter(new THREE.Vector3());
  controls.target.copy(centre);
  const distance = 1.3 * Math.max(size.y, size.x) / (2 * Math.tan(THREE.MathUtils.degToRad(camera.fov / 2)));
  camera.position.set(centre.x, centre.y + 0.1 * size.y, centre.z + distance);
  camera.near = distance / 100;
  camera.far = distance * 10;
  camera.updateProjectionMatrix();
}

async function showRig(keepCamera = false) {
  await load(`/api/jobs/${job.id}/files/glb?v=${job.version}`);
  if (!keepCamera) frameCamera();
  $('progress').hidden = true;
  $('result').hidden = false;
  $('delete').hidden = false;
  for (const kind of ['glb', 'json', 'bvh']) $(`dl-${kind}`).href = `/api/jobs/${job.id}/files/${kind}`;
  $('joints').innerHTML = '';
  for (const [name, confidence] of Object.entries(job.confidence)) {
    const item = document.createElement('li');
    item.dataset.joint = name;
    item.textContent = `${name} ${confidence.toFixed(2)}`;
    if (job.low_confidence.includes(name)) item.className = 'low';
    if (confidence === 1) item.className = 'moved';
    $('joints').appendChild(item);
  }
  const low = job.low_confidence.length;
  const missing = (job.missing_files || []).length ? `; not in the upload: ${job.missing_files.join(', ')}` : '';
  say(`Rigged ${job.name}: 21 joints${low ? `, ${low} with low confidence` : ''} (units ${job.units})${missing}.`,
    'ok');
  document.body.dataset.state = 'done';
  document.body.dataset.version = job.version;
}

// ------------------------------------------------------------------ dragging a joint

function pointer(event) {
  const rect = canvas.getBoundingClientRect();
  return new THREE.Vector2(((event.clientX - rect.left) / rect.width) * 2 - 1,
    -((event.clientY - rect.top) / rect.height) * 2 + 1);
}

canvas.addEventListener('pointerdown', (event) => {
  if (!markers.length || mixer) return;  // corrections are made in the rest pose
  raycaster.setFromCamera(pointer(event), camera);
  const hit = raycaster.intersectObjects(markers)[0];
  if (!hit) return;
  const normal = camera.getWorldDirection(new THREE.Vector3()).negate();
  dragging = { marker: hit.object, plane: new THREE.Plane().setFromNormalAndCoplanarPoint(normal, hit.object.position) };
  controls.enabled = false;
  canvas.setPointerCapture(event.pointerId);
});

canvas.addEventListener('pointermove', (event) => {
  if (!dragging) return;
  raycaster.setFromCamera(pointer(event), camera);
  raycaster.ray.intersectPlane(dragging.plane, dragging.marker.position);
});

canvas.addEventListener('pointerup', async () => {
  if (!dragging) return;
  const { marker } = dragging;
  controls.enabled = true;
  // the server wants input coordinates: the GLB's scene extras hold the map to them
  const toInput = new THREE.Matrix4().fromArray(model.userData.scanrig.to_input);
  const position = marker.position.clone().applyMatrix4(toInput);
  say(`Moving ${marker.userData.name}: recomputing the skin…`);
  const response = await fetch(`/api/jobs/${job.id}/joints`, {
    method: 'PUT', headers: { 'Content-Type': 'application/json' },
    body: JSON.stringify({ joints: { [marker.userData.name]: position.toArray() } }),
  });
  const status = await response.json();
  dragging = null;
  if (!response.ok) return say(status.error, 'error');
  job = status;
  await showRig(true);
});

// for the browser test: where a joint is on the page (to drag it), and the playing
// clip's joints as three.js poses them at a time (metres, the GLB's frame)
window.scanrigViewer = {
  animationUrl: null,
  jointsAt(seconds) {
    mixer.setTime(seconds);
    model.updateMatrixWorld(true);
    return Object.fromEntries(markers.map((m) => [m.userData.name,
      m.userData.bone.getWorldPosition(new THREE.Vector3()).toArray()]));
  },
  jointOnPage(name) {
    const marker = markers.find((m) => m.userData.name === name);
    const p = marker.position.clone().project(camera);
    const rect = canvas.getBoundingClientRect();
    return [rect.left + (p.x + 1) / 2 * rect.width, rect.top + (1 - p.y) / 2 * rect.height];
  },
};

// ------------------------------------------------------------------ animation, downloads, delete

async function listMotions() {
  const { motions } = await (await fetch('/api/motions')).json();
  for (const motion of motions) $('motion').add(new Option(motion.replaceAll('_', ' '), motion));
}
listMotions();

async function listSkeletons() {
  const { skeletons } = await (await fetch('/api/skeletons')).json();
  for (const name of skeletons) $('skeleton').add(new Option(name, name));
}
listSkeletons();

async function listFormats() {
  const { meshes, points, archives } = await (await fetch('/api/formats')).json();
  $('file').accept = [...new Set([...meshes, ...points, ...archives])].join(',');
  const names = (suffixes) => suffixes.map((s) => s.slice(1).toUpperCase()).join(', ');
  $('formats').textContent = `${names(meshes)} meshes; ${names(points)} point clouds; `
    + `a ${names(archives)} of one with its textures; any orientation and units`;
}
listFormats();

$('play').addEventListener('click', async () => {
  say('Retargeting the motion…');
  const response = await fetch(`/api/jobs/${job.id}/animation?motion=${encodeURIComponent($('motion').value)}`,
    { method: 'POST' });
  const body = await response.json();
  if (!response.ok) return say(body.error, 'error');
  const gltf = await load(body.url);
  followed.last = null;
  mixer = new THREE.AnimationMixer(model);
  mixer.clipAction(gltf.animations[0]).play();
  window.scanrigViewer.animationUrl = body.url;
  say(`Playing ${$('motion').value}.`, 'ok');
});

$('rest').addEventListener('click', async () => {
  mixer = null;
  await showRig(true);
});

$('delete').addEventListener('click', async () => {
  await fetch(`/api/jobs/${job.id}`, { method: 'DELETE' });
  forget(job.id);
  clear();
  job = null;
  history.replaceState(null, '', location.pathname);
  say('Deleted.');
  document.body.dataset.state = 'idle';
});

$('file').addEventListener('change', (e) => { if (e.target.files[0]) upload(e.target.files[0]); e.target.value = ''; });
const drop = $('drop');
drop.addEventListener('dragover', (e) => { e.preventDefault(); drop.classList.add('over'); });
drop.addEventListener('dragleave', () => drop.classList.remove('over'));
drop.addEventListener('drop', (e) => {
  e.preventDefault();
  drop.classList.remove('over');
  if (e.dataTransfer.files[0]) upload(e.dataTransfer.files[0]);
});

listJobs();
const linked = new URLSearchParams(location.hash.slice(1)).get('job');
if (linked) openJob(linked);
