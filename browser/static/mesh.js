// MI Browser 3-D viewer: the textured mesh of a stereo pair (GLB), orbit and zoom.
//
// The mesh is in the camera models' frame (metres); the view starts where the left MI camera
// was, looking along its axis with its image "down" as screen down, so the first view is the
// left image draped on its relief. The MI texture is shown unlit (MeshBasicMaterial): its
// shading is the rock's own. Drag to orbit, wheel to zoom, right-drag to pan.
import * as THREE from "./vendor/three/build/three.module.js";
import { OrbitControls } from "./vendor/three/examples/jsm/controls/OrbitControls.js";
import { GLTFLoader } from "./vendor/three/examples/jsm/loaders/GLTFLoader.js";

const section = document.getElementById("mesh-viewer");
if (section) {
  const canvas = section.querySelector("canvas");
  const status = section.querySelector(".mesh-status");
  const camera = JSON.parse(section.dataset.camera || "null");
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x202020);
  const view = new THREE.PerspectiveCamera(25, 1, 1e-4, 10);
  const controls = new OrbitControls(view, canvas);
  controls.enableDamping = false;

  function resize() {
    const width = canvas.clientWidth || 640;
    const height = canvas.clientHeight || 480;
    renderer.setSize(width, height, false);
    view.aspect = width / height;
    view.updateProjectionMatrix();
  }

  function render() {
    renderer.render(scene, view);
  }

  function frame(object) {
    const box = new THREE.Box3().setFromObject(object);
    const centre = box.getCenter(new THREE.Vector3());
    const radius = box.getSize(new THREE.Vector3()).length() / 2;
    const distance = radius / Math.tan(THREE.MathUtils.degToRad(view.fov / 2));
    const axis = camera ? new THREE.Vector3(...camera.axis).normalize()
      : new THREE.Vector3(0, 0, 1);
    view.up.copy(camera ? new THREE.Vector3(...camera.down).negate().normalize()
      : new THREE.Vector3(0, -1, 0));
    view.position.copy(centre).addScaledVector(axis, -distance);
    view.near = distance / 100;
    view.far = distance * 100;
    view.updateProjectionMatrix();
    controls.target.copy(centre);
    controls.update();
  }

  new GLTFLoader().load(
    section.dataset.src,
    (gltf) => {
      gltf.scene.traverse((node) => {
        if (node.isMesh) {
          const map = node.material.map || null;
          node.material = new THREE.MeshBasicMaterial({ map, side: THREE.DoubleSide });
        }
      });
      scene.add(gltf.scene);
      resize();
      frame(gltf.scene);
      render();
      section.dataset.loaded = "true";
      if (status) status.textContent = "";
    },
    undefined,
    (error) => {
      section.dataset.loaded = "error";
      if (status) status.textContent = "could not load the mesh: " + error;
    },
  );
  controls.addEventListener("change", render);
  window.addEventListener("resize", () => { resize(); render(); });
}
