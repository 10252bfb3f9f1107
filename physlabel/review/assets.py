"""The pages' style sheet and scripts (inlined into each page, so an exported page is one
file plus its pictures and opens from disk without a server)."""

CSS = """
*{box-sizing:border-box}
body{font:14px/1.4 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#1d1d1f;background:#f6f6f4}
header{display:flex;gap:18px;align-items:center;padding:8px 16px;background:#24292f;color:#fff}
header a{color:#fff;text-decoration:none;font-weight:600}
header .mode{margin-left:auto;font-size:12px;opacity:.8}
main{padding:12px 16px}
h1{font-size:18px;margin:6px 0 10px}
h2{font-size:15px;margin:14px 0 6px}
table{border-collapse:collapse;background:#fff}
th,td{padding:3px 8px;border-bottom:1px solid #e3e3e3;text-align:left;vertical-align:top}
th{background:#eee;font-weight:600;position:sticky;top:0}
tr.sel td{background:#fff2b3}
tr.qrow{cursor:pointer}
.chip{display:inline-block;padding:0 6px;margin:1px 2px;border-radius:8px;background:#e8e8ff;font-size:12px}
.chip.bad{background:#ffd9d9}.chip.ok{background:#d7f5dc}
.sw{display:inline-block;width:11px;height:11px;border-radius:2px;margin-right:4px;vertical-align:-1px;border:1px solid #0003}
#banner{display:none;padding:8px 12px;margin:0 0 10px;border-radius:4px;background:#fff3cd;border:1px solid #e0c060}
#banner.err{background:#ffe0e0;border-color:#d08080}
#banner.ok{background:#e0f5e0;border-color:#80c080}
.legend{display:flex;flex-wrap:wrap;gap:4px 12px;margin:4px 0 10px}
.legend button{border:1px solid #ccc;background:#fff;border-radius:4px;padding:2px 6px;cursor:pointer;font:inherit}
.legend kbd,.keys kbd{font:11px monospace;background:#eee;border:1px solid #bbb;border-radius:3px;padding:0 3px}
.layout{display:grid;grid-template-columns:minmax(0,1fr) 420px;gap:14px}
.views{display:flex;flex-wrap:wrap;gap:8px}
figure{margin:0;background:#fff;padding:4px;border:1px solid #ddd}
figcaption{font-size:12px;color:#555}
.stage{position:relative;width:260px}
.stage img{display:block;width:100%;height:auto;image-rendering:auto}
.stage svg{position:absolute;inset:0;width:100%;height:100%}
path.outline{fill:transparent;stroke-width:2;vector-effect:non-scaling-stroke;cursor:pointer;fill-rule:evenodd}
path.outline.track{stroke-width:3;fill:rgba(255,255,255,.18)}
path.outline.sel{stroke-width:4;fill:rgba(255,255,0,.30)}
.side{background:#fff;border:1px solid #ddd;padding:10px;align-self:start;position:sticky;top:8px}
.side img.panel{width:100%;border:1px solid #ccc}
.side pre{white-space:pre-wrap;word-break:break-all;background:#f3f3f3;padding:6px;font-size:12px;max-height:180px;overflow:auto}
.prov{margin:4px 0;padding-left:18px}
form.correct{display:grid;grid-template-columns:auto 1fr;gap:4px 8px;align-items:center;margin-top:8px}
form.correct input[type=number]{width:70px}
form.correct .row{grid-column:1/3;display:flex;gap:8px;align-items:center}
.muted{color:#777;font-size:12px}
.plots{display:flex;flex-wrap:wrap;gap:16px}
.plot{background:#fff;border:1px solid #ddd;padding:8px}
"""

# Shared by every page: the banner (messages, lock refusals) and the message kept across a reload.
COMMON_JS = r"""
function banner(text, kind){const b=document.getElementById('banner');b.textContent=text;b.className=kind||'';b.style.display=text?'block':'none';}
(function(){const f=sessionStorage.getItem('physlabel-flash');if(f){sessionStorage.removeItem('physlabel-flash');banner(f,'ok');}})();
function typing(e){const t=e.target.tagName;return t==='INPUT'||t==='SELECT'||t==='TEXTAREA';}
"""

QUEUE_JS = r"""
(function(){
const rows=[...document.querySelectorAll('tr.qrow')];let i=0;
function mark(){rows.forEach((r,k)=>r.classList.toggle('sel',k===i));if(rows[i])rows[i].scrollIntoView({block:'nearest'});}
rows.forEach((r,k)=>r.addEventListener('click',()=>{location.href=r.dataset.href;}));
document.addEventListener('keydown',e=>{
  if(typing(e)||e.ctrlKey||e.metaKey||e.altKey)return;
  if(e.key==='j'||e.key==='ArrowDown'||e.key==='n'){i=Math.min(rows.length-1,i+1);mark();e.preventDefault();}
  else if(e.key==='k'||e.key==='ArrowUp'||e.key==='p'){i=Math.max(0,i-1);mark();e.preventDefault();}
  else if(e.key==='Enter'&&rows[i]){location.href=rows[i].dataset.href;}
});
mark();
})();
"""

OBJECT_JS = r"""
(function(){
const D=JSON.parse(document.getElementById('data').textContent);
const KEYS='1234567890-=';
const mats=D.materials, byName={};mats.forEach(m=>byName[m.name]=m);
const parts=D.parts, byKey={};parts.forEach(p=>byKey[p.key]=p);
let sel=null;
const $=id=>document.getElementById(id);
const form=$('correct');
function colour(p){return p.final&&byName[p.final.material]?byName[p.final.material].colour:'#9a9a9a';}
function sameTrack(p,q){return p&&q&&p.track&&p.track===q.track;}
function paint(){
  const s=byKey[sel];
  document.querySelectorAll('path.outline').forEach(el=>{const p=byKey[el.dataset.key];
    el.style.stroke=p?colour(p):'#9a9a9a';el.classList.toggle('sel',el.dataset.key===sel);
    el.classList.toggle('track',el.dataset.key!==sel&&sameTrack(p,s));});
  document.querySelectorAll('tr.prow').forEach(r=>r.classList.toggle('sel',r.dataset.key===sel));
}
function esc(t){return String(t==null?'':t).replace(/[&<>"]/g,c=>({'&':'&amp;','<':'&lt;','>':'&gt;','"':'&quot;'}[c]));}
function range(x){return x&&x.shore_scale?`Shore ${x.shore_scale} ${x.shore_min}\u2013${x.shore_max}`:'';}
function detail(p){
  const f=p.final, a=p.answer;let h=`<h2>view ${esc(p.view)} \u00b7 part ${p.part}${p.track?' \u00b7 track '+esc(p.track)+' ('+(D.tracks[p.track]||[]).length+' views)':''}</h2>`;
  h+=`<div id="label"><b>${f?'<span class="sw" style="background:'+colour(p)+'"></span>'+esc(f.material):'no label'}</b> ${f?esc(range(f)):''} <span class="chip">${f?esc(f.source):'none'}</span></div>`;
  h+='<ul class="prov">';
  if(a)h+=`<li>query: ${esc(a.material||'-')} ${esc(range(a))} confidence ${a.confidence==null?'-':Number(a.confidence).toFixed(2)} <span class="chip ${a.status==='accepted'?'ok':'bad'}">${esc(a.status)}</span></li>`;
  else h+='<li>query: no answer</li>';
  if(p.composite)h+=`<li>correction (composite): ${esc(p.composite)}</li>`;
  if(p.vote)h+=`<li>vote: ${esc(p.vote.winner)} (${esc(Object.entries(p.vote.votes||{}).map(([k,v])=>k+' '+v).join(', '))}; margin ${p.vote.margin})</li>`;
  if(p.human)h+=`<li>human: ${esc(p.human.material)} ${esc(range(p.human))} ${p.human.reviewer?'by '+esc(p.human.reviewer):''} ${esc(p.human.time)}${p.human.stale?' <span class="chip bad">stale: '+esc(p.human.stale)+'</span>':''}</li>`;
  h+='</ul>';
  if(p.reasons.length)h+='<div>'+p.reasons.map(r=>`<span class="chip ${r==='corrected'?'ok':'bad'}">${esc(r)}</span>`).join('')+'</div>';
  h+=`<img class="panel" alt="query image of view ${esc(p.view)} part ${p.part}" src="${esc(p.panel)}">`;
  h+=`<div class="muted">what the model answered (query record):</div><pre id="raw">${esc(JSON.stringify(a||null,null,1))}</pre>`;
  $('detail').innerHTML=h;
}
function fill(p){
  const src=p.human&&!p.human.stale?p.human:(p.final&&p.final.shore_min!=null?p.final:null);
  const m=p.final?p.final.material:(p.answer&&p.answer.material)||mats[0].name;
  form.material.value=m;
  const t=src||{shore_scale:byName[m].shore.scale,shore_min:byName[m].shore.min,shore_max:byName[m].shore.max};
  form.scale.value=t.shore_scale;form.lo.value=t.shore_min;form.hi.value=t.shore_max;
  const n=p.track?(D.tracks[p.track]||[]).length:1;
  $('trackinfo').textContent=n>1?`(${n} views)`:'(seen in this view only)';
}
function select(k,scroll){
  if(!byKey[k])return;sel=k;history.replaceState(null,'','#'+k);const p=byKey[k];detail(p);fill(p);paint();
  const r=document.querySelector(`tr.prow[data-key="${k}"]`);if(r&&scroll!==false)r.scrollIntoView({block:'nearest'});
}
function step(d){const i=parts.findIndex(p=>p.key===sel);const j=i+d;
  if(j>=0&&j<parts.length)select(parts[j].key);
  else if(j>=parts.length&&D.next)location.href=D.next;else if(j<0&&D.prev)location.href=D.prev;}
function chooseMaterial(name){
  const p=byKey[sel];if(!p)return;const m=byName[name];form.material.value=name;
  const current=(p.human&&!p.human.stale)?p.human:p.final;
  if(!current||current.material!==name||current.shore_min==null){form.scale.value=m.shore.scale;form.lo.value=m.shore.min;form.hi.value=m.shore.max;}
}
async function post(url,body,done){
  if(!D.live){banner('This is a static export: it shows the labels but cannot change them. Run `physlabel review WS` to correct.','err');return;}
  banner('saving\u2026','');
  let r,j;
  try{r=await fetch(url,{method:'POST',headers:{'Content-Type':'application/json'},body:JSON.stringify(body)});j=await r.json();}
  catch(e){banner('the review server does not answer ('+e+'); nothing was written','err');return;}
  if(!r.ok){banner(j.error||('error '+r.status),'err');return;}
  sessionStorage.setItem('physlabel-flash',j.message||done);location.reload();
}
function target(){const p=byKey[sel];if(!p){banner('no part selected','err');throw new Error('no part selected');}return {object_id:D.object_id,view:p.view,part:p.part,track:form.track.checked,
  reviewer:form.reviewer.value.trim()||null};}
function save(){if(!byKey[sel]){banner('this object has no segmented parts to correct','err');return;}localStorage.setItem('physlabel-reviewer',form.reviewer.value.trim());
  post(D.api+'correct',{...target(),material:form.material.value,shore_scale:form.scale.value,
    shore_min:Number(form.lo.value),shore_max:Number(form.hi.value)},'saved');}
function remove(){if(!byKey[sel]){banner('this object has no segmented parts to correct','err');return;}post(D.api+'remove',target(),'removed');}
form.addEventListener('submit',e=>{e.preventDefault();save();});
$('remove').addEventListener('click',e=>{e.preventDefault();remove();});
form.material.addEventListener('change',()=>chooseMaterial(form.material.value));
form.reviewer.value=localStorage.getItem('physlabel-reviewer')||D.reviewer||'';
document.querySelectorAll('path.outline').forEach(el=>el.addEventListener('click',()=>select(el.dataset.key)));
document.querySelectorAll('tr.prow').forEach(r=>r.addEventListener('click',()=>select(r.dataset.key,false)));
document.querySelectorAll('.legend button').forEach(b=>b.addEventListener('click',()=>{chooseMaterial(b.dataset.material);save();}));
document.addEventListener('keydown',e=>{
  if(e.ctrlKey||e.metaKey||e.altKey)return;
  if(typing(e)){if(e.key==='Escape')e.target.blur();return;}
  const k=KEYS.indexOf(e.key);
  if(k>=0&&k<mats.length){chooseMaterial(mats[k].name);save();e.preventDefault();}
  else if(e.key==='n'||e.key==='j'||e.key==='ArrowDown'||e.key==='ArrowRight'){step(1);e.preventDefault();}
  else if(e.key==='p'||e.key==='k'||e.key==='ArrowUp'||e.key==='ArrowLeft'){step(-1);e.preventDefault();}
  else if(e.key==='t'){form.track.checked=!form.track.checked;}
  else if(e.key==='Enter'){save();e.preventDefault();}
  else if(e.key==='Delete'||e.key==='Backspace'||e.key==='x'){remove();e.preventDefault();}
  else if(e.key===']'&&D.next){location.href=D.next;}
  else if(e.key==='['&&D.prev){location.href=D.prev;}
});
if(!D.live){form.querySelectorAll('input,select,button').forEach(el=>el.disabled=true);}
const start=decodeURIComponent(location.hash.slice(1));
select(byKey[start]?start:(parts[0]&&parts[0].key));
})();
"""
