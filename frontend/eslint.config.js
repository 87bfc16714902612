// ESLint for the pages' scripts: plain ES modules run by the browser as they are, with
// ESLint's recommended rules. plotly.js is loaded by a classic <script> before the session
// page's modules and is the global Plotly.
import js from "@eslint/js";
import globals from "globals";

export default [
  js.configs.recommended,
  {
    files: ["js/**/*.js"],
    languageOptions: {
      ecmaVersion: "latest",
      sourceType: "module",
      globals: { ...globals.browser, Plotly: "readonly" },
    },
    linterOptions: { reportUnusedDisableDirectives: "error" },
  },
];
