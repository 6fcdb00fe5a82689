// `npm run build`: three.js + OrbitControls (what vendor.js lists) → one minified ES module in
// service/dashboard/vendor/, with three's licence, committed so serving and testing need no npm.
import { copyFileSync, readFileSync } from "node:fs";
import { build } from "esbuild";

const out = new URL("../service/dashboard/vendor/", import.meta.url);
const three = JSON.parse(readFileSync(new URL("node_modules/three/package.json", import.meta.url)));

await build({
  entryPoints: [new URL("vendor.js", import.meta.url).pathname],
  outfile: new URL("three.module.min.js", out).pathname,
  bundle: true,
  format: "esm",
  target: "es2020",
  minify: true,
  legalComments: "eof",
  banner: {
    js: `// three.js ${three.version} (MIT, see three.LICENSE) + OrbitControls: built by dashboard/, do not edit`,
  },
});
copyFileSync(new URL("node_modules/three/LICENSE", import.meta.url), new URL("three.LICENSE", out));
