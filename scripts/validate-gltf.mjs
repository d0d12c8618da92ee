// Khronos glTF validator (npm package gltf-validator) on .glb / .gltf files: prints one JSON line per file
// ({file, errors, warnings, infos, messages: the first 20 issues, errors first}) and exits 1 if any file has errors.
// Usage: node scripts/validate-gltf.mjs FILE...   (finds gltf-validator via NODE_PATH, or in
// out/cache/gltf-validator/node_modules: `make gltf-validator` installs it there)
import { createRequire } from 'module';
import { readFileSync } from 'fs';
import path from 'path';
import { fileURLToPath } from 'url';

const here = path.dirname(fileURLToPath(import.meta.url));
const roots = [...(process.env.NODE_PATH || '').split(path.delimiter).filter(Boolean), path.join(here, '..', 'out', 'cache', 'gltf-validator', 'node_modules')];
let validator = null;
for (const r of roots) {
  try {
    validator = createRequire(path.join(r, 'x.js'))('gltf-validator');
    break;
  } catch (e) {}
}
if (!validator) {
  console.error('gltf-validator not found (npm install gltf-validator, or make gltf-validator)');
  process.exit(2);
}
let failed = false;
for (const file of process.argv.slice(2)) {
  const data = new Uint8Array(readFileSync(file));
  const report = await validator.validateBytes(data, {
    uri: file,
    maxIssues: 0,
    externalResourceFunction: (uri) => new Promise((resolve, reject) => {
      try { resolve(new Uint8Array(readFileSync(path.join(path.dirname(file), decodeURIComponent(uri))))); } catch (e) { reject(e.toString()); }
    }),
  });
  const i = report.issues;
  const messages = [...i.messages].sort((a, b) => a.severity - b.severity).slice(0, 20).map((m) => `${['error', 'warning', 'info', 'hint'][m.severity]} ${m.code} ${m.pointer || ''}: ${m.message}`);
  console.log(JSON.stringify({ file, errors: i.numErrors, warnings: i.numWarnings, infos: i.numInfos, messages }));
  if (i.numErrors > 0) failed = true;
}
process.exit(failed ? 1 : 0);
