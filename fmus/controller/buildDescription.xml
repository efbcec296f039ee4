<?xml version="1.0" encoding="UTF-8"?>
<fmiBuildDescription fmiVersion="3.0">
  <BuildConfiguration modelIdentifier="pzt_controller">
    <SourceFileSet language="C99">
      <SourceFile name="model.c"/>
      <SourceFile name="fmi2Functions.c"/>
    </SourceFileSet>
  </BuildConfiguration>
</fmiBuildDescription>
