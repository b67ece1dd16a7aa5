// Builds the console into web/dist: the page's own files from src/, and from node_modules only
// the modules the page imports (followed import by import), with bare specifiers such as 'three'
// rewritten to relative paths. No bundler, no CDN: the browser loads plain ES modules from
// `vlink serve`, nothing else.
import { mkdirSync, readFileSync, rmSync, writeFileSync, copyFileSync, readdirSync, statSync } from 'node:fs';
import { dirname, join, relative, resolve, sep } from 'node:path';
import { fileURLToPath } from 'node:url';

const here = dirname(fileURLToPath(import.meta.url));
const src = join(here, 'src');
const modules = join(here, 'node_modules');
const dist = join(here, 'dist');

// Bare specifiers the page and its libraries use, and the file each names.
const BARE = [
  ['three/examples/jsm/', 'three/examples/jsm/'],
  ['three/addons/', 'three/examples/jsm/'],
  ['three', 'three/build/three.module.js'],
  ['urdf-loader', 'urdf-loader/src/URDFLoader.js'],
  ['uplot', 'uplot/dist/uPlot.esm.js'],
];

function bareTarget(spec) {
  for (const [prefix, target] of BARE) {
    if (prefix.endsWith('/') ? spec.startsWith(prefix) : spec === prefix) {
      return join(modules, prefix.endsWith('/') ? target + spec.slice(prefix.length) : target);
    }
  }
  return null;
}

// Where a source file goes in dist/.
function outPath(file) {
  if (file.startsWith(src + sep)) return join(dist, relative(src, file));
  if (file.startsWith(modules + sep)) return join(dist, 'vendor', relative(modules, file));
  throw new Error(`build: ${file} is outside src/ and node_modules/`);
}

const IMPORT = /(\b(?:import|export)\b[^'"`;]*?\bfrom\s*|\bimport\s*\(?\s*)(['"])([^'"]+)\2/g;
const done = new Set();

function buildModule(file) {
  if (done.has(file)) return;
  done.add(file);
  let text;
  try {
    text = readFileSync(file, 'utf8');
  } catch (e) {
    throw new Error(`build: cannot read ${file} (did npm install run?): ${e.message}`);
  }
  const out = outPath(file);
  const rewritten = text.replace(IMPORT, (whole, head, quote, spec) => {
    let target;
    if (spec.startsWith('.')) target = resolve(dirname(file), spec);
    else {
      target = bareTarget(spec);
      if (!target) throw new Error(`build: ${relative(here, file)} imports '${spec}', which build.mjs does not map`);
    }
    buildModule(target);
    let rel = relative(dirname(out), outPath(target)).split(sep).join('/');
    if (!rel.startsWith('.')) rel = './' + rel;
    return `${head}${quote}${rel}${quote}`;
  });
  mkdirSync(dirname(out), { recursive: true });
  writeFileSync(out, rewritten);
}

rmSync(dist, { recursive: true, force: true });
mkdirSync(dist, { recursive: true });
for (const name of readdirSync(src)) {
  const file = join(src, name);
  if (statSync(file).isDirectory()) continue;
  if (name.endsWith('.js')) buildModule(file);
  else copyFileSync(file, join(dist, name));
}
// Stylesheets of the libraries.
mkdirSync(join(dist, 'vendor'), { recursive: true });
copyFileSync(join(modules, 'uplot/dist/uPlot.min.css'), join(dist, 'vendor/uPlot.min.css'));
console.log(`web/dist: ${done.size} modules`);
